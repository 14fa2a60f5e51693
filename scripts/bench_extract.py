"""Helper of scripts/bench-extract.sh (runs in the pinned venv: torch, safetensors).

  tune BASE TUNED [--rank K] [--noise E] [--seed S]
      TUNED = BASE with, on every 2-D weight but the embeddings and lm_head, a known
      change Δ = U diag(σ) Vᵀ of rank K (σ_i = 0.05·‖W‖_F·2^-i, U, V random
      orthonormal) plus Gaussian noise of std E·rms(W); stored in BASE's dtype, one
      shard at a time (memory: one shard).
  errors BASE TUNED LORA... [--json OUT]
      per target module of each LoRA directory: ‖ΔW − s·B·A‖_F / ‖ΔW‖_F against the
      exact ΔW = W_TUNED − W_BASE (f64), s = lora_alpha/r (rank_pattern and
      alpha_pattern honoured); a module a LoRA lacks counts as error 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file


def shards(d: Path):
    idx = d / "model.safetensors.index.json"
    if idx.exists():
        return sorted(set(json.loads(idx.read_text())["weight_map"].values()))
    return ["model.safetensors"]


def tuned_name(name: str, shape) -> bool:
    return len(shape) == 2 and name.endswith(".weight") and "embed" not in name and "lm_head" not in name


def tune(a):
    base, out = Path(a.base), Path(a.tuned)
    out.mkdir(parents=True, exist_ok=False)
    for f in base.iterdir():
        if not f.name.endswith(".safetensors"):
            (out / f.name).write_bytes(f.read_bytes())
    gen = torch.Generator().manual_seed(a.seed)
    for sh in shards(base):
        tensors = {}
        with safe_open(str(base / sh), "pt") as f:
            meta = f.metadata()
            for name in f.keys():
                w = f.get_tensor(name)
                if tuned_name(name, w.shape):
                    m, n = w.shape
                    w32 = w.float()
                    k = min(a.rank, m, n)
                    u, _ = torch.linalg.qr(torch.randn(m, k, generator=gen))
                    v, _ = torch.linalg.qr(torch.randn(n, k, generator=gen))
                    sig = 0.05 * w32.norm() * 0.5 ** torch.arange(k, dtype=torch.float32)
                    rms = w32.pow(2).mean().sqrt()
                    d = (u * sig) @ v.T + a.noise * rms * torch.randn(m, n, generator=gen)
                    w = (w32 + d).to(w.dtype)
                tensors[name] = w.contiguous()
        save_file(tensors, str(out / sh), metadata=meta)
        print(f"tuned {sh}", file=sys.stderr)


def lora_of(d: Path):
    cfg = json.loads((d / "adapter_config.json").read_text())
    f = safe_open(str(d / "adapter_model.safetensors"), "pt")
    return cfg, f, set(f.keys())


def errors(a):
    base, tuned = Path(a.base), Path(a.tuned)
    loras = [(Path(p), *lora_of(Path(p))) for p in a.lora]
    rows = []
    for sh in shards(base):
        with safe_open(str(base / sh), "pt") as fb, safe_open(str(tuned / sh), "pt") as ft:
            for name in fb.keys():
                if not name.endswith(".weight"):
                    continue
                wb = fb.get_tensor(name)
                if not tuned_name(name, wb.shape):
                    continue
                dw = ft.get_tensor(name).double() - wb.double()
                norm = float(dw.norm())
                if norm == 0.0:
                    continue
                module = name[: -len(".weight")]
                row = {"module": module, "shape": list(wb.shape), "delta_fro": norm}
                for d, cfg, f, keys in loras:
                    ka = f"base_model.model.{module}.lora_A.weight"
                    kb = f"base_model.model.{module}.lora_B.weight"
                    if ka not in keys:
                        row[d.name] = {"rel_error": 1.0, "rank": 0}
                        continue
                    r = cfg.get("rank_pattern", {}).get(module, cfg["r"])
                    alpha = cfg.get("alpha_pattern", {}).get(module, cfg["lora_alpha"])
                    A = f.get_tensor(ka).double()
                    B = f.get_tensor(kb).double()
                    err = float((dw - (alpha / r) * (B @ A)).norm()) / norm
                    row[d.name] = {"rel_error": err, "rank": int(A.shape[0])}
                rows.append(row)
    summary = {}
    for d, *_ in loras:
        e = sorted(r[d.name]["rel_error"] for r in rows)
        summary[d.name] = {
            "targets": len(e),
            "median_rel_error": e[len(e) // 2],
            "max_rel_error": e[-1],
            "missing": sum(1 for r in rows if r[d.name]["rank"] == 0),
        }
    out = {"summary": summary, "targets": rows}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("tune")
    t.add_argument("base")
    t.add_argument("tuned")
    t.add_argument("--rank", type=int, default=8)
    t.add_argument("--noise", type=float, default=1e-3)
    t.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("errors")
    e.add_argument("base")
    e.add_argument("tuned")
    e.add_argument("lora", nargs="+")
    e.add_argument("--json")
    a = p.parse_args()
    torch.set_num_threads(int(__import__("os").environ.get("THREADS", "2")))
    {"tune": tune, "errors": errors}[a.cmd](a)


if __name__ == "__main__":
    main()
