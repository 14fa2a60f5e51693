"""`torch.svd_lowrank(W, q=16, niter=2)` on every target of a gse init, timed without
the reads: the SVD the public VLA-GSE code and PEFT's fast PiSSA run at every training
start. Used by scripts/bench-svd-lowrank.sh.

Usage: python bench_svd_lowrank.py MODEL_DIR ADAPTER_CONFIG THREADS [INIT_REPORT]
Prints `svd_lowrank_seconds S` (the sum over targets of the SVD alone) and the count;
with gse's init_report.json, also the f32 bytes gse's Lanczos passes streamed
(Σ passes·m·n·4) and the rate its SVD stage read them at, per worker. With
GSE_RESIDUALS=1 it also measures, untimed, svd_lowrank's triplets by gse's certificate
(`max(‖W v − σ u‖, ‖Wᵀ u − σ v‖) / σ₁` in float64, worst over the 16 triplets):
the tolerance at which gse's own SVD is as accurate (`residual_worst`, and the median
over targets).
"""

import json
import sys
import time
from pathlib import Path

import torch
from safetensors import safe_open


def main():
    model, config, threads = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    report = json.loads(Path(sys.argv[4]).read_text()) if len(sys.argv) > 4 else None
    passes = {t["name"]: t["passes"] for t in report["targets"]} if report else {}
    streamed = 0
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    targets = json.loads(config.read_text())["target_modules"]
    index = model / "model.safetensors.index.json"
    where = json.loads(index.read_text())["weight_map"] if index.exists() else None
    handles = {}
    total, count = 0.0, 0
    worst = []
    check = bool(int(__import__("os").environ.get("GSE_RESIDUALS", "0")))
    for t in targets:
        name = f"{t}.weight"
        f = model / (where[name] if where else "model.safetensors")
        if f not in handles:
            handles[f] = safe_open(str(f), "pt")
        w = handles[f].get_tensor(name).to(torch.float32)
        streamed += passes.get(name, 0) * w.numel() * 4
        start = time.perf_counter()
        u, s, v = torch.svd_lowrank(w, q=16, niter=2)
        total += time.perf_counter() - start
        count += 1
        if check:
            w64, u64, s64, v64 = w.double(), u.double(), s.double(), v.double()
            r1 = (w64 @ v64 - u64 * s64).norm(dim=0)
            r2 = (w64.T @ u64 - v64 * s64).norm(dim=0)
            worst.append(float(torch.maximum(r1, r2).max() / s64.max()))
        del u, s, v, w
    print(f"targets {count}")
    print(f"svd_lowrank_seconds {total:.3f}")
    if worst:
        worst.sort()
        print(f"residual_worst {worst[-1]:.3e} residual_median {worst[len(worst) // 2]:.3e}")
    if report:
        svd = report["summary"]["stage_seconds"]["svd"]
        print(f"gse Lanczos passes streamed {streamed / 1e9:.1f} GB of f32 W: {streamed / 1e9 / svd:.2f} GB/s per worker")


if __name__ == "__main__":
    main()
