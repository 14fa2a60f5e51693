"""Helpers shared by the tests (not fixtures)."""

from __future__ import annotations

import logging

import torch


def load_hf_model(model_dir, dtype=torch.float32):
    """The synthesized checkpoint as a transformers Qwen3VLForConditionalGeneration.

    The tiny synth config loads with no missing or unexpected keys and runs text-only
    forwards; its vision tower does not run (a known gse-side issue), so the tests
    train on text only.
    """
    from transformers import Qwen3VLForConditionalGeneration
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    logging.getLogger("transformers").setLevel(logging.ERROR)
    return Qwen3VLForConditionalGeneration.from_pretrained(str(model_dir), dtype=dtype)
