#!/usr/bin/env bash
# `gse init --method pissa` against PEFT's own PiSSA init on the same full-size
# Qwen3-VL-4B (synth: real names and shapes, bf16), rank RANK, THREADS threads, timed
# with `/usr/bin/time -v` (wall, peak RSS). PEFT runs inside `get_peft_model`, as it
# does at every training start: `init_lora_weights="pissa_niter_4"` (torch.svd_lowrank,
# unseeded) on every target, and `"pissa"` (a full SVD per target, about 35 minutes
# for all 356 on 2 cores) on the seven text targets of layer 0, against gse on the same
# seven; PEFT's model load is timed apart (`load_s`; `init_s` is get_peft_model).
#
# Usage: bash scripts/bench-pissa.sh [WORKDIR]   (default: ./gse-bench-extract, whose
#   base model scripts/bench-extract.sh writes; synthesized here when missing)
# Environment: THREADS (default 2), RANK (default 16), SCALE=tiny for a smoke run,
#   SUBSET (regex of the full-SVD comparison, default layer 0's text projections).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=bench-common.sh
. scripts/bench-common.sh

rm -rf "$work/pissa"
timed gse-pissa "$gse" --threads "$threads" --no-progress init "$base" --method pissa \
  --rank "$rank" --out "$work/pissa"
timed peft-pissa-niter-4 "$py" scripts/bench_pissa.py "$base" "$rank" pissa_niter_4
subset=${SUBSET:-'.*language_model\.layers\.0\.(self_attn|mlp)\.[a-z_]+_proj'}
rm -rf "$work/pissa-subset"
timed gse-pissa-subset "$gse" --threads "$threads" --no-progress init "$base" --method pissa \
  --rank "$rank" --target "^(?:$subset)\$" --out "$work/pissa-subset"
timed peft-pissa-subset "$py" scripts/bench_pissa.py "$base" "$rank" pissa "$subset"
