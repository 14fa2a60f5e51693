#!/usr/bin/env python3
"""Predict `gse init` times of other models from one measured run.

Fits the per-target worker-seconds of a measured `init_report.json` (SVD, decode,
factors and, unless --no-base, the backbone) to `t = a·m·n + b·(m + n)` by least
squares: the `m·n` term is the GEMM passes over W (and the backbone product), the
`m + n` term the per-pass orthogonalization, small SVDs and certificate. Applies the
fit to the targets that `gse budget CONFIG --output-format json` lists for each
config (by kind: shape × count) and prints the predicted worker-seconds and wall time
on THREADS workers, for 1 and N machines (`--part I/N` balances by m·n; the join
reads the checkpoint again and writes the output: `write_gb_per_s`).

Usage: python3 scripts/predict-init.py REPORT.json [--gse target/release/gse]
         [--threads 2] [--shards 1,4,8] [--no-base] [--moe-experts] CONFIG.json...
(`--moe-experts` plans the fused MoE experts as targets, as `gse init --moe-experts`.)
Only the standard library is used.
"""

from __future__ import annotations

import argparse
import json
import subprocess


def fit(report: dict, with_backbone: bool):
    rows = []
    for t in report["targets"]:
        if t.get("skipped"):
            continue
        m, n = t["shape"]
        s = t["seconds"]
        y = s["svd"] + s["decode"] + s["factors"] + (s["backbone"] if with_backbone else 0.0)
        rows.append((m * n, m + n, y))
    # Normal equations of y ≈ a·x1 + b·x2.
    s11 = sum(x1 * x1 for x1, _, _ in rows)
    s12 = sum(x1 * x2 for x1, x2, _ in rows)
    s22 = sum(x2 * x2 for _, x2, _ in rows)
    t1 = sum(x1 * y for x1, _, y in rows)
    t2 = sum(x2 * y for _, x2, y in rows)
    det = s11 * s22 - s12 * s12
    a = (t1 * s22 - t2 * s12) / det
    b = (s11 * t2 - s12 * t1) / det
    return a, b


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("report")
    ap.add_argument("configs", nargs="+")
    ap.add_argument("--gse", default="target/release/gse")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shards", default="1,4,8")
    ap.add_argument("--no-base", action="store_true")
    ap.add_argument("--moe-experts", action="store_true")
    args = ap.parse_args()
    report = json.load(open(args.report))
    a, b = fit(report, not args.no_base)
    summ = report["summary"]
    read_gb = summ["bytes_read"] / 1e9
    # The writer (base/ mirror, or only hashes with --no-base) overlaps the workers; a
    # join does the same work alone: seconds per GB of checkpoint.
    writer_s_per_gb = summ["stage_seconds"]["write"] / read_gb

    def predict(targets, gb, share=1.0, joined=False):
        work = sum(a * m * n + b * (m + n) for m, n in targets)
        compute = work * share / args.threads
        writer = writer_s_per_gb * gb
        return work, (compute + writer) if joined else max(compute, writer * share)

    # Calibration: the model's wall for the measured run against its real wall.
    own = [tuple(t["shape"]) for t in report["targets"] if not t.get("skipped")]
    _, own_wall = predict(own, read_gb)
    calib = summ["wall_seconds"] / own_wall
    print(
        f"fit: t = {a * 1e9:.2f} s per 10^9 m·n + {b * 1e6:.2f} s per 10^6 (m+n) per target; "
        f"writer {writer_s_per_gb:.2f} s/GB; measured wall {summ['wall_seconds']:.1f} s = "
        f"{calib:.2f} x the model (applied below)"
    )
    for cfg in args.configs:
        out = subprocess.run(
            [args.gse, "budget", cfg, "--output-format", "json"] + (["--moe-experts"] if args.moe_experts else []),
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        d = json.loads(out)
        targets = [tuple(k["shape"]) for k in d["by_kind"] for _ in range(k["targets"])]
        gb = 2 * d["base_params"] / 1e9  # bf16
        work, wall = predict(targets, gb)
        line = [f"{d['model']}: {len(targets)} targets, {gb:.1f} GB bf16, {work:.0f} worker-s, 1 machine {wall * calib:.0f} s"]
        for n in (int(x) for x in args.shards.split(",")):
            # LPT on m·n, as `--part` deals the targets; then the join alone.
            loads = [0.0] * n
            for w in sorted((m * k for m, k in targets), reverse=True):
                loads[loads.index(min(loads))] += w
            share = max(loads) / sum(loads)
            _, wall_n = predict(targets, gb, share, joined=True)
            line.append(f"{n} machines + join {wall_n * calib:.0f} s")
        print("; ".join(line))


if __name__ == "__main__":
    main()
