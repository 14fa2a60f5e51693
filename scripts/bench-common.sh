# Sourced by scripts/bench-extract.sh and scripts/bench-pissa.sh (from the repository
# root, with their arguments): sets `work` (the first argument, default
# ./gse-bench-extract), `threads`, `rank` and `scale` (THREADS, RANK, SCALE), builds gse (release), finds the pinned venv's python
# (`py`), prints the machine, synthesizes the Qwen3-VL-4B at `scale` into `base` unless
# it exists, and defines `timed`.
work=${1:-gse-bench-extract}
threads=${THREADS:-2}
rank=${RANK:-16}
scale=${SCALE:-full}
export HF_HUB_OFFLINE=1 THREADS="$threads"
cargo build --release --locked --quiet
gse=./target/release/gse
py=$(bash scripts/python-env.sh)
mkdir -p "$work"
echo "== machine: $(lscpu | sed -n 's/^Model name:[[:space:]]*//p'), $(nproc) CPUs, $(free -g | awk '/Mem:/ {print $2}') GiB"
base=$work/base-$scale
if [ ! -d "$base" ]; then
  "$gse" --threads "$threads" --no-progress -q synth --model qwen3-vl-4b --scale "$scale" --out "$base"
fi

# `timed LABEL CMD…` runs CMD under
# `/usr/bin/time -v` with its output in "$work/LABEL.log.out" and the timing in
# "$work/LABEL.log", prints the wall time, peak RSS and CMD's stdout, and stops the
# script (naming the log) when CMD fails. Needs `work` set.
timed() {
  local label=$1
  shift
  local log=$work/$label.log
  echo "== $label: $*"
  if ! /usr/bin/time -v "$@" >"$log.out" 2>"$log"; then
    tail -20 "$log.out" "$log" >&2
    echo "$(basename "$0"): \`$label\` failed (log: $log)" >&2
    exit 1
  fi
  echo "wall time: $(sed -n 's/^[[:space:]]*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$log")"
  echo "peak RSS:  $(($(sed -n 's/^[[:space:]]*Maximum resident set size (kbytes): //p' "$log") / 1024)) MiB"
  cat "$log.out"
}
