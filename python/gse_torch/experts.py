"""MoE experts as targets (``gse init --moe-experts``).

A fused expert tensor holds every expert of one MoE block, ``X = ….mlp.experts.gate_up_proj``
``[E, a, b]``; each expert ``e`` is a target of its own, module path ``X.e``, whose
``[out, in]`` matrix is ``X[e]`` or ``X[e]ᵀ``. Which one follows transformers
(``Transpose(1, 2, check_dims=True)`` at load): a stored shape equal to the
parameter's ``[E, out, in]`` is kept, any other is transposed; the hidden size that
tells them apart is the block's router ``….mlp.gate.weight`` ``[E, hidden]``
(formats/gse-adapter.md, "MoE experts").

:class:`GSEExperts` replaces a fused-experts module (transformers'
``Qwen3VLMoeTextExperts``) whose targeted experts become :class:`~gse_torch.layer.GSELinear`
layers. It computes that module's contract, ``forward(hidden [T, H], top_k_index [T, k],
top_k_weights [T, k]) → [T, H]``: for each token and each of its ``k`` experts ``e``
with weight ``w``, ``gate, up = chunk(gate_up_e(x), 2)``, ``y += w · down_e(act(gate) · up)``,
in the same loop order (experts in increasing index, ``index_add_``), so with every
expert's change zero it returns the original module's output bit for bit.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .family import fused_experts
from .format import GSEFormatError
from .layer import GSELinear

# The fused expert parameters of every family file (gse_torch/families/*.json), in the
# order transformers' module defines them: (suffix, side of each expert's [out, in]
# matrix that is the hidden size, the block's router in place of the suffix).
FUSED = tuple((x["suffix"], x["hidden"], x["router"]) for x, _ in fused_experts())


def _fused(name: str) -> Optional[Tuple[str, str, str]]:
    for f in FUSED:
        if name == f[0] or name.endswith("." + f[0]):
            return f
    return None


def fused_of(name: str) -> Optional[Tuple[str, str]]:
    """``(suffix, hidden side)`` of a fused expert tensor name, else ``None``."""
    f = _fused(name)
    return None if f is None else (f[0], f[1])


def expert_target(target: str) -> Optional[Tuple[str, int]]:
    """``(tensor, e)`` of an expert target ``X.e``, else ``None``."""
    tensor, _, idx = target.rpartition(".")
    if idx.isdigit() and fused_of(tensor) is not None:
        return tensor, int(idx)
    return None


def transposed(tensor: str, shape, router_shape) -> bool:
    """Whether each expert of fused tensor ``tensor`` (stored ``shape``) is stored as
    its matrix transposed, given its router's shape ``[E, hidden]``."""
    suffix, side = fused_of(tensor)
    if router_shape is None or len(router_shape) != 2 or router_shape[0] != shape[0]:
        raise GSEFormatError(f"`{tensor}` has no router `[{shape[0]}, hidden]` to tell its orientation")
    hidden, (a, b) = router_shape[1], shape[1:]
    as_is, flipped = (b == hidden, a == hidden) if side == "in" else (a == hidden, b == hidden)
    if as_is:
        return False
    if flipped:
        return True
    raise GSEFormatError(f"`{tensor}` is {list(shape)}: neither of its last dimensions is the hidden size {hidden}")


def router_of(tensor: str) -> str:
    """The router ``[E, hidden]`` of the block a fused expert tensor belongs to."""
    suffix, _, router = _fused(tensor)
    return tensor[: len(tensor) - len(suffix)] + router


class GSEExperts(nn.Module):
    """A fused-experts module with GSE layers on its targeted experts (module docs).

    ``layers[param][e]`` is the :class:`GSELinear` of expert ``e`` of parameter
    ``param`` (``gate_up_proj`` or ``down_proj``); other experts use the module's own
    frozen weights. The GSE layers are registered as ``gse_<param>.<e>``.
    """

    def __init__(self, experts: nn.Module, layers: Dict[str, Dict[int, GSELinear]]):
        super().__init__()
        self.num_experts = experts.gate_up_proj.shape[0]
        self.act_fn = experts.act_fn
        self.gate_up_proj = experts.gate_up_proj
        self.down_proj = experts.down_proj
        for p in ("gate_up_proj", "down_proj"):
            setattr(self, f"gse_{p}", nn.ModuleDict({str(e): l for e, l in layers.get(p, {}).items()}))

    def _linear(self, param: str, e: int, x: torch.Tensor) -> torch.Tensor:
        layers = getattr(self, f"gse_{param}")
        if str(e) in layers:
            return layers[str(e)](x)
        return F.linear(x, getattr(self, param)[e])

    def forward(self, hidden_states: torch.Tensor, top_k_index: torch.Tensor, top_k_weights: torch.Tensor):
        out = torch.zeros_like(hidden_states)
        with torch.no_grad():
            mask = F.one_hot(top_k_index, num_classes=self.num_experts + 1).permute(2, 1, 0)
            hit = torch.greater(mask.sum(dim=(-1, -2)), 0).nonzero()
        for e in hit:
            e = int(e[0])
            if e == self.num_experts:
                continue
            pos, tok = torch.where(mask[e])
            x = hidden_states[tok]
            gate, up = self._linear("gate_up_proj", e, x).chunk(2, dim=-1)
            h = self._linear("down_proj", e, self.act_fn(gate) * up)
            h = h * top_k_weights[tok, pos, None]
            out.index_add_(0, tok, h.to(out.dtype))
        return out


__all__ = ["FUSED", "GSEExperts", "expert_target", "fused_of", "transposed"]
