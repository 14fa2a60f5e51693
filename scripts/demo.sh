#!/usr/bin/env bash
# The main job on the built-in default input: synthesize a tiny Qwen3-VL-4B-shaped
# checkpoint (real tensor names and structure, generated weights), plan and budget
# it, initialize the GSE experts, verify the invariants, fold the experts back, and
# write the init's report page (open gse-demo/report.html in a browser).
# Usage: bash scripts/demo.sh [WORKDIR]   (default: ./gse-demo)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-gse-demo}
cargo build --release --locked --quiet
gse=./target/release/gse
mkdir -p "$work"
set -x
"$gse" synth --model qwen3-vl-4b --scale tiny --files 2 --out "$work/model" --force
"$gse" inspect "$work/model" | tail -n 20
"$gse" budget "$work/model" --action-head oft
"$gse" init "$work/model" --out "$work/gse" --force
"$gse" verify "$work/gse" --original "$work/model"
"$gse" merge "$work/gse" --out "$work/merged" --force
"$gse" report "$work/gse" --out "$work/report.html" --force
