#!/usr/bin/env bash
# Larger than memory: init, verify and merge of the full-size Qwen3-VL-4B (8.9 GB bf16)
# inside a memory cgroup limited to LIMIT (default 4 GiB), which counts the page cache
# of everything read and written against the limit. Needs root and a cgroup v1 memory
# controller (/sys/fs/cgroup/memory) or cgroup v2 (/sys/fs/cgroup/unified or
# /sys/fs/cgroup); prints, per command, wall time, peak RSS (/usr/bin/time -v) and the
# cgroup's peak usage.
#
# Usage: bash scripts/bench-memory-limit.sh [WORKDIR]   (default ./gse-bench)
# Environment: THREADS (default 2), LIMIT (bytes, default 4 GiB), MODEL (another
#   checkpoint instead of the synthesized 4B, e.g. `gse synth --model qwen3-vl-8b
#   --scale full` output); SKIP_MERGE=1 leaves the merge out (it needs as much disk
#   again as the checkpoint).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-gse-bench}
threads=${THREADS:-2}
limit=${LIMIT:-$((4 << 30))}
cargo build --release --locked --quiet
gse=$PWD/target/release/gse
mkdir -p "$work"
model=${MODEL:-$work/model}
if [ -z "${MODEL:-}" ] && [ ! -f "$model/model.safetensors.index.json" ]; then
  "$gse" --threads "$threads" --no-progress synth --model qwen3-vl-4b --scale full \
    --files 2 --out "$model" --force
fi
du -sh "$model"

name=gse-bench-$$
if [ -d /sys/fs/cgroup/memory ]; then
  cg=/sys/fs/cgroup/memory/$name
  mkdir "$cg"
  echo "$limit" >"$cg/memory.limit_in_bytes"
  peak() { cat "$cg/memory.max_usage_in_bytes"; }
  reset() { echo 0 >"$cg/memory.max_usage_in_bytes"; }
else
  root=/sys/fs/cgroup/unified
  [ -d "$root" ] || root=/sys/fs/cgroup
  cg=$root/$name
  mkdir "$cg"
  echo "$limit" >"$cg/memory.max"
  peak() { cat "$cg/memory.peak" 2>/dev/null || echo n/a; }
  reset() { :; }
fi
trap 'echo $$ > "$(dirname "$cg")/cgroup.procs" 2>/dev/null || true; rmdir "$cg" 2>/dev/null || true' EXIT
echo $$ >"$cg/cgroup.procs"
echo "== cgroup $cg, limit $((limit >> 20)) MiB"

run() {
  local label=$1
  shift
  reset
  local log=$work/$label.memlimit.log
  /usr/bin/time -v "$@" >"$log.out" 2>"$log"
  local wall rss
  wall=$(grep 'Elapsed (wall clock)' "$log" | awk '{print $NF}')
  rss=$(grep 'Maximum resident set size' "$log" | awk '{print $NF}')
  echo "$label: wall $wall, peak RSS $((rss / 1024)) MiB, cgroup peak $(( $(peak) >> 20 )) MiB"
  grep -E '^(initialized|verify|merged)' "$log" || true
}
run init "$gse" --threads "$threads" --no-progress init "$model" --out "$work/init-ml" --force
run verify "$gse" --threads "$threads" --no-progress verify "$work/init-ml" --original "$model"
if [ -z "${SKIP_MERGE:-}" ]; then
  run merge "$gse" --threads "$threads" --no-progress merge "$work/init-ml" --out "$work/merged-ml" --force
fi
rm -rf "$work/init-ml" "$work/merged-ml"
