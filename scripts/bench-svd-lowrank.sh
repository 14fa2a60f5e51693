#!/usr/bin/env bash
# Issue 26's comparison: `gse init --no-base` of the full-size Qwen3-VL-4B (every
# triplet certified) against `torch.svd_lowrank(W, q=16, niter=2)` on the same 356
# targets (what the public VLA-GSE code and PEFT's fast PiSSA run, uncertified), same
# threads, same run, same machine. Prints both, the ratio gse / torch and the CPU model.
# torch's figure excludes reading and decoding the weights (gse's includes them, and
# its whole run: plan, decode, SVD, factors, write); gse's SVD stage worker-seconds
# are printed beside it. The shards are read once first, so both run with the page
# cache full. Before each of the two, one more read of the cached shards (`cat`, one
# thread) is timed and printed as a probe of the memory bandwidth the instance gives
# at that moment: the instances drift, and gse streams about twice the bytes torch does.
#
# Usage: bash scripts/bench-svd-lowrank.sh [WORKDIR]   (default ./gse-bench-extract; the
#   full-size base model is synthesized there once, 8.9 GB)
# Environment: THREADS (default 2), RANK (default 16), SCALE=tiny for a smoke run,
#   RUNS (default 1: gse then torch, repeated RUNS times, alternating), SIMD=avx2 to
#   run both as on a CPU without AVX-512 (gse `--simd avx2`; torch with
#   ATEN_CPU_CAPABILITY=avx2, and MKL_ENABLE_INSTRUCTIONS=AVX2 for its BLAS and LAPACK),
#   EQUAL=1 to add one pair at equal accuracy: torch again, its 16 triplets measured by
#   gse's certificate (untimed), then gse certified at that tolerance (`--svd-tol` =
#   svd_lowrank's worst residual), and their ratio.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=bench-common.sh
. scripts/bench-common.sh
runs=${RUNS:-1}
gse_simd=()
torch_env=()
case ${SIMD:-} in
  '') ;;
  avx2) gse_simd=(--simd avx2)
    torch_env=(ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 ONEDNN_MAX_CPU_ISA=AVX2) ;;
  avx512) gse_simd=(--simd avx512) ;;
  *) echo "$(basename "$0"): SIMD must be avx2 or avx512, got \`$SIMD\`" >&2; exit 2 ;;
esac
# The figures are for the page cache full, as after earlier jobs: read the shards once
# (gse leaves the cache as it finds it, so a run that finds the model uncached drops
# what it read, and the next run finds it uncached again).
cat "$base"/*.safetensors >/dev/null
if command -v fincore >/dev/null; then
  echo "== page cache: $(fincore --noheadings --output RES,SIZE "$base"/*.safetensors | awk '{print $1 " of " $2}' | paste -sd ' ' -) resident"
fi
# GB/s of one timed `cat` of the cached shards.
probe() {
  local t0 t1
  t0=$(date +%s.%N)
  cat "$base"/*.safetensors >/dev/null
  t1=$(date +%s.%N)
  "$py" -c 'import os,sys; t=float(sys.argv[2])-float(sys.argv[1]); print(f"{sum(map(os.path.getsize,sys.argv[3:]))/t/1e9:.1f}")' \
    "$t0" "$t1" "$base"/*.safetensors
}
for i in $(seq 1 "$runs"); do
  rm -rf "$work/nb"
  probe_gse=$(probe)
  timed "gse-no-base-$i" "$gse" --threads "$threads" --no-progress "${gse_simd[@]}" init "$base" --no-base \
    --rank "$rank" --out "$work/nb"
  gse_wall=$("$py" -c 'import json,sys; s=json.load(open(sys.argv[1]))["summary"]; print(s["wall_seconds"], s["stage_seconds"]["svd"])' "$work/nb/init_report.json")
  probe_torch=$(probe)
  timed "torch-svd-lowrank-$i" env "${torch_env[@]}" "$py" scripts/bench_svd_lowrank.py "$base" "$work/nb/adapter_config.json" "$threads" \
    "$work/nb/init_report.json"
  torch_s=$(sed -n 's/^svd_lowrank_seconds //p' "$work/torch-svd-lowrank-$i.log.out")
  read -r wall svd <<<"$gse_wall"
  "$py" -c 'import sys; w,s,t=map(float,sys.argv[1:4]); print(f"== run {sys.argv[4]}: gse init --no-base {w:.1f} s (SVD stage {s:.1f} worker-s), torch.svd_lowrank {t:.1f} s: ratio {w/t:.2f} (memory probe before each: {sys.argv[5]} / {sys.argv[6]} GB/s)")' \
    "$wall" "$svd" "$torch_s" "$i" "$probe_gse" "$probe_torch"
done
if [ "${EQUAL:-0}" = 1 ]; then
  # svd_lowrank's accuracy by gse's own measure, then gse certified at exactly that.
  timed torch-svd-lowrank-accuracy env "${torch_env[@]}" GSE_RESIDUALS=1 "$py" scripts/bench_svd_lowrank.py "$base" \
    "$work/nb/adapter_config.json" "$threads"
  torch_s=$(sed -n 's/^svd_lowrank_seconds //p' "$work/torch-svd-lowrank-accuracy.log.out")
  tol=$(sed -n 's/^residual_worst \([^ ]*\) .*/\1/p' "$work/torch-svd-lowrank-accuracy.log.out")
  rm -rf "$work/nb-equal"
  timed gse-no-base-equal "$gse" --threads "$threads" --no-progress "${gse_simd[@]}" init "$base" --no-base \
    --rank "$rank" --svd-tol "$tol" --out "$work/nb-equal"
  "$py" - "$work/nb-equal/init_report.json" "$torch_s" "$tol" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))["summary"]
w, t, tol = s["wall_seconds"], float(sys.argv[2]), sys.argv[3]
print(f"== at equal accuracy (--svd-tol {tol}, svd_lowrank's worst residual; gse's worst "
      f"{s['worst_residual']:.2e}): gse init --no-base {w:.1f} s, torch.svd_lowrank {t:.1f} s: "
      f"ratio {w / t:.2f}")
PY
fi
