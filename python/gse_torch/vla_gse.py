"""The public VLA-GSE code's checkpoints (``VLA_GSE/gse_peft/gse``, formats/vla-gse.md).

``gse export ADAPTER --format vla-gse`` writes a gse adapter as that code's state dict
(safetensors); ``gse import FILE --format vla-gse --init ADAPTER`` reads a trained one
back. Training runs of that code save ``torch.save`` files (``.pt``), whose alias keys
(``…moe_layer.default.{generalized,specialized}_experts.{j}.lora_{A,B}.weight`` and
``…moe_layer.default.gate.weight``) share storage with the primary keys, which
safetensors refuses: :func:`pt_to_safetensors` drops them and writes the rest.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Dict

import torch

# A key of a GSE layer in that layout (anything else of the model is not one).
_GSE_KEY = re.compile(
    r"\.(base_layer\.(weight|bias)|lora_[AB]\.default\.\d+\.weight|lora_gating\.default\.weight"
    r"|moe_layer\.default\.((generalized|specialized)_experts\.\d+\.(lora_[AB]\.weight|scaling)|gate\.weight))$"
)
_ALIAS = re.compile(r"\.moe_layer\.default\.((generalized|specialized)_experts\.\d+\.lora_[AB]\.weight|gate\.weight)$")


def is_alias(key: str) -> bool:
    """Whether ``key`` is one of the layout's aliases of a primary key."""
    return _ALIAS.search(key) is not None


def gse_state_dict(state: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """The GSE keys of ``state`` without the aliases, as contiguous CPU tensors."""
    out = {}
    for k, v in state.items():
        if not isinstance(v, torch.Tensor) or _GSE_KEY.search(k) is None or is_alias(k):
            continue
        out[k] = v.detach().to("cpu").contiguous().clone()
    return out


def pt_to_safetensors(pt_path, out_path) -> Path:
    """Convert a ``torch.save`` state dict of the VLA-GSE code (``.pt``; a dict, or one
    under ``"state_dict"``/``"model"``) to a safetensors file that ``gse import`` reads:
    the GSE keys only (base layers, experts, routers, scaling buffers), aliases dropped.
    Written beside ``out_path`` and renamed into place."""
    from safetensors.torch import save_file

    obj = torch.load(pt_path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise ValueError(f"`{pt_path}` does not hold a state dict")
    sd = gse_state_dict(obj)
    if not sd:
        raise ValueError(f"`{pt_path}` holds no VLA-GSE key (…lora_A.default.0.weight, …)")
    out = Path(out_path)
    tmp = out.with_name(f".{out.name}.gse-partial-{os.getpid()}")
    try:
        save_file(sd, str(tmp), metadata={"format": "pt", "layout": "vla-gse"})
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out
