#!/usr/bin/env bash
# Benchmark of `gse init` on the full-size Qwen3-VL-4B: synthesizes the checkpoint
# (real names and shapes, bf16, about 8.9 GB, two shards) unless WORKDIR/model exists,
# then times with `/usr/bin/time -v`:
#   1. the whole init (356 targets, truncated certified SVD);
#   2. the three largest targets (`layers\.0\.mlp\.`: gate/up [9728, 2560], down
#      [2560, 9728]) with the truncated SVD, then with `--svd exact` (dense f64).
# For each: wall time, peak RSS, and gse's summary lines.
#
# Usage: bash scripts/bench-init.sh [WORKDIR]        (default: ./gse-bench)
# Environment: THREADS (default 2); SCALE=tiny for a quick smoke run of the script;
#   REFERENCE=1 also checks run 2 and 3 with tests/reference/init_reference.py
#   (numpy, exact SVD of each target; a few minutes and ~4 GB of memory at full size).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-gse-bench}
threads=${THREADS:-2}
scale=${SCALE:-full}
cargo build --release --locked --quiet
gse=./target/release/gse
mkdir -p "$work"
model=$work/model
if [ "$scale" != full ]; then
  model=$work/model-$scale
fi
if [ ! -f "$model/model.safetensors.index.json" ] && [ ! -f "$model/model.safetensors" ]; then
  echo "== synthesizing Qwen3-VL-4B ($scale) into $model"
  "$gse" --threads "$threads" --no-progress synth --model qwen3-vl-4b --scale "$scale" \
    --files 2 --out "$model" --force
fi
du -sh "$model"

# bench LABEL OUT [INIT FLAGS…]: one timed init, its figures, and its summary lines.
bench() {
  local label=$1 out=$2
  shift 2
  local log=$work/$label.log
  echo "== $label: gse init${*:+ $*} (--threads $threads)"
  if ! /usr/bin/time -v "$gse" --threads "$threads" --no-progress \
    init "$model" --out "$out" --force "$@" >"$log.out" 2>"$log"; then
    cat "$log.out" "$log" >&2
    echo "bench-init: \`$label\` failed (log: $log)" >&2
    exit 1
  fi
  local wall rss
  wall=$(sed -n 's/^[[:space:]]*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$log")
  rss=$(sed -n 's/^[[:space:]]*Maximum resident set size (kbytes): //p' "$log")
  echo "wall time: $wall"
  echo "peak RSS:  $((rss / 1024)) MiB"
  grep -E '^(initialized|worst SVD|warning)' "$log" || true
}

largest='layers\.0\.mlp\.'
bench full "$work/gse-full"
bench largest-truncated "$work/gse-largest-truncated" --target "$largest"
bench largest-exact "$work/gse-largest-exact" --target "$largest" --svd exact

if [ "${REFERENCE:-0}" = 1 ]; then
  for run in largest-truncated largest-exact; do
    echo "== numpy reference on $run"
    python3 tests/reference/init_reference.py --model "$model" --out "$work/gse-$run" \
      --target "$largest"
  done
fi
