#!/usr/bin/env python3
"""Print the README's table of model families: for every published size (one with a hub
id) of every family file (python/gse_torch/families/*.json), what `gse budget CONFIG --output-format json`
says of its fixture config at the defaults (rank 16, 8 experts), without and with the
OpenVLA-OFT action head (action dimension 7).

Usage: python3 scripts/families-table.py [--update-readme] [GSE_BINARY]
  GSE_BINARY       default: target/release/gse
  --update-readme  write the table into README.md between its markers instead of printing it

Standard library only. tests/it/readme.rs runs it and checks that the README's table
is its output, so the table is never typed by hand.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def budget(gse: str, config: Path, *flags: str) -> dict:
    out = subprocess.run([gse, "budget", str(config), "--output-format", "json", "-q", *flags],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def millions(n: int) -> str:
    return f"{n / 1e6:,.1f}M"


def billions(n: int) -> str:
    return f"{n / 1e9:,.2f}B"


BEGIN = "<!-- families-table: begin (scripts/families-table.py) -->\n"
END = "<!-- families-table: end -->"


def main() -> None:
    args = sys.argv[1:]
    update = "--update-readme" in args
    args = [a for a in args if a != "--update-readme"]
    gse = args[0] if args else str(REPO / "target" / "release" / "gse")
    rows = [
        "| family | size | parameters | targets | GSE parameters | trainable | with the OFT head |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for path in sorted((REPO / "python" / "gse_torch" / "families").glob("*.json")):
        family = json.loads(path.read_text(encoding="utf-8"))
        for size in family["sizes"]:
            # A size without a hub id is a config of gse's own (the vLLM-sized tiny
            # Qwen3-VLs), a few million parameters: its budget says nothing about a
            # published model, which is what the table is for.
            if size.get("hub") is None:
                continue
            config = REPO / "fixtures" / "configs" / size["fixture"] / "config.json"
            plain = budget(gse, config)
            oft = budget(gse, config, "--action-head", "oft")
            rows.append(
                f"| {family['name']} | `{size['hub']}` | {billions(plain['base_params'])} "
                f"| {plain['targets']} | {millions(plain['gse_params'])} "
                f"| {plain['trainable_percent']:.2f}% | {oft['trainable_percent']:.2f}% |"
            )
    table = "\n".join(rows) + "\n"
    if not update:
        sys.stdout.write(table)
        return
    readme = REPO / "README.md"
    text = readme.read_text(encoding="utf-8")
    start = text.index(BEGIN) + len(BEGIN)
    end = text.index(END, start)
    readme.write_text(text[:start] + table + text[end:], encoding="utf-8")


if __name__ == "__main__":
    main()
