"""gse_torch: the PyTorch companion of gse (VLA-GSE adapters for Qwen3-VL).

- :class:`GSELinear`: the GSE layer (formats/forward-io.md), with per-forward
  routing (``f``, ``P``, ``L_bal``) and accumulated routing statistics.
- :func:`load_adapter`: wrap a model's target linears with a gse adapter directory.
- :func:`save_adapter`: write a trained adapter directory that ``gse verify`` and
  ``gse merge`` accept.
- :func:`aux_loss`: ``α · Σ_layers L_bal`` of the latest forward.
"""

from .adapter import load_adapter, load_layer, save_adapter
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

__all__ = [
    "GSELinear",
    "GSEFormatError",
    "Routing",
    "aux_loss",
    "collect_routing_stats",
    "gse_layers",
    "load_adapter",
    "load_layer",
    "read_config",
    "reset_routing_stats",
    "route",
    "save_adapter",
]
