"""Model families as data: the JSON files in ``gse_torch/families/`` that the gse binary
embeds at build time (formats/family.md). gse_torch reads the same files, so what a
family's fused MoE expert parameters are, and how they are oriented, is written once.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import List, Optional, Tuple

FORMAT = "gse-family"
FORMAT_VERSION = 1


@lru_cache(maxsize=None)
def families() -> Tuple[dict, ...]:
    """Every family file, parsed, in file-name order (as the binary embeds them)."""
    out = []
    for p in sorted((Path(__file__).parent / "families").glob("*.json")):
        f = json.loads(p.read_text(encoding="utf-8"))
        if f.get("format") != FORMAT or f.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"`{p}` is not a {FORMAT} version {FORMAT_VERSION} file")
        out.append(f)
    return tuple(out)


def by_model_type(model_type: str) -> Optional[dict]:
    """The family whose ``model_types`` hold ``model_type``, else ``None``."""
    return next((f for f in families() if model_type in f["model_types"]), None)


def fused_experts() -> List[Tuple[dict, int]]:
    """Every fused expert parameter of every family with its position in its family's
    list (the order transformers' module defines them)."""
    return [(x, i) for f in families() for i, x in enumerate(f.get("fused_experts", []))]


def legacy_prefixes() -> List[Tuple[str, str]]:
    """``(current, older)`` module-path prefixes of every family (a transformers release
    renamed them; an adapter made on either layout loads on the other)."""
    out: List[Tuple[str, str]] = []
    for f in families():
        for new, old in f.get("legacy_prefixes", []):
            if (new, old) not in out:
                out.append((new, old))
    return out


__all__ = ["by_model_type", "families", "fused_experts", "legacy_prefixes"]
