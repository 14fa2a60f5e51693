#!/usr/bin/env bash
# Side by side: `gse extract` and mergekit's `mergekit-extract-lora` on the same pair of
# full-size Qwen3-VL-4B checkpoints at the same rank (issue 25). The pair: the synth
# model (real names and shapes, bf16, ~8.9 GB) and a copy with a known rank-8 change
# plus noise on every linear weight (scripts/bench_extract.py tune). Both tools run
# with THREADS threads under `/usr/bin/time -v` (wall time, peak RSS); then
# scripts/bench_extract.py measures every target's ‖ΔW − s·B·A‖/‖ΔW‖ of both outputs
# against the exact ΔW in f64. mergekit 0.1.5 is installed into its own venv
# (~/.cache/gse/mergekit-venv, --no-deps; torch, transformers and peft come from the
# pinned venv of scripts/python-env.sh through a .pth file).
#
# Usage: bash scripts/bench-extract.sh [WORKDIR]    (default: ./gse-bench-extract)
# Environment: THREADS (default 2), RANK (default 16), SCALE=tiny for a smoke run.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=bench-common.sh
. scripts/bench-common.sh
mkv=$HOME/.cache/gse/mergekit-venv
if [ ! -x "$mkv/bin/mergekit-extract-lora" ]; then
  python3 -m venv "$mkv"
  "$mkv/bin/pip" install -q --no-deps mergekit==0.1.5 click==8.2.1 pydantic==2.14.4 \
    pydantic-core==2.50.5 annotated-types typing-inspection immutables==0.21 accelerate==1.16.0
  "$py" -c 'import site; print(site.getsitepackages()[0])' \
    >"$("$mkv/bin/python" -c 'import site; print(site.getsitepackages()[0])')/zz-pinned-venv.pth"
fi
tuned=$work/tuned-$scale
if [ ! -d "$tuned" ]; then
  "$py" scripts/bench_extract.py tune "$base" "$tuned" --rank 8 --noise 1e-3
fi
du -sh "$base" "$tuned"

rm -rf "$work/gse" "$work/mergekit"
timed gse "$gse" --threads "$threads" --no-progress -q extract "$base" "$tuned" \
  --rank "$rank" --out "$work/gse"
timed mergekit "$mkv/bin/mergekit-extract-lora" --model "$tuned" --base-model "$base" \
  --out-path "$work/mergekit" --max-rank "$rank" -j "$threads" --no-copy-tokenizer \
  --no-write-model-card
echo "== per-target ‖ΔW − s·B·A‖/‖ΔW‖ against the exact ΔW (f64)"
"$py" scripts/bench_extract.py errors "$base" "$tuned" "$work/gse" "$work/mergekit" \
  --json "$work/errors.json"
