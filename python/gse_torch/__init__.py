"""gse_torch: the PyTorch companion of gse (VLA-GSE adapters for Qwen3-VL).

- :class:`GSELinear`: the GSE layer (formats/forward-io.md), with per-forward
  routing (``f``, ``P``, ``L_bal``) and accumulated routing statistics.
- :func:`load_adapter`: wrap a model's target linears with a gse adapter directory
  (and, for ``init --moe-experts``, its fused MoE experts: :class:`GSEExperts`).
- :func:`save_adapter`: write a trained adapter directory that ``gse verify`` and
  ``gse merge`` accept.
- :func:`aux_loss`: ``α · Σ_layers L_bal`` of the layers that ran since its previous call.
- :func:`apply_residual`: the residual model of an adapter-only PiSSA/OLoRA init
  (``gse init --method pissa|olora --no-base``), rebuilt in place for PEFT.
- With peft installed, ``import gse_torch`` registers GSE as a PEFT method
  (:mod:`gse_torch.peft_method`).
"""

from .adapter import load_adapter, load_layer, save_adapter
from .pissa import apply_residual
from .experts import GSEExperts
from .format import GSEFormatError, read_config
from .layer import (
    GSELinear,
    Routing,
    aux_loss,
    collect_routing_stats,
    gse_layers,
    reset_routing_stats,
    route,
)

__version__ = "0.1.0"


def register_peft():
    """Register GSE as a PEFT method (``PeftModel.from_pretrained(model, gse_dir)``)."""
    from .peft_method import register_peft as _register

    return _register()


def _register_peft_if_installed():
    import importlib.util
    import warnings

    if importlib.util.find_spec("peft") is None:
        return
    try:
        register_peft()
    except Exception as err:  # an incompatible peft must not break the package
        warnings.warn(f"gse_torch: GSE not registered with peft: {err}")


_register_peft_if_installed()

__all__ = [
    "GSEExperts",
    "GSELinear",
    "GSEFormatError",
    "Routing",
    "aux_loss",
    "collect_routing_stats",
    "gse_layers",
    "load_adapter",
    "load_layer",
    "read_config",
    "register_peft",
    "reset_routing_stats",
    "route",
    "save_adapter",
]
