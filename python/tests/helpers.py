"""Helpers shared by the tests (not fixtures)."""

from __future__ import annotations

import logging

import torch


def quiet_transformers():
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    logging.getLogger("transformers").setLevel(logging.ERROR)


def load_hf_model(model_dir, dtype=torch.float32):
    """The synthesized checkpoint as a transformers Qwen3VLForConditionalGeneration
    (it loads with no missing or unexpected keys; text and image+text forwards run)."""
    from transformers import Qwen3VLForConditionalGeneration

    quiet_transformers()
    return Qwen3VLForConditionalGeneration.from_pretrained(str(model_dir), dtype=dtype)
