#!/usr/bin/env bash
# Times one gse command in a stated page-cache state, as users run it.
#
# Usage: bash scripts/bench-page-cache.sh STATE MODEL GSE_ARGS...
#   STATE  warm  caches dropped, then MODEL's files read into the page cache (memory
#                otherwise free);
#          cold  every cache dropped first (echo 3 > /proc/sys/vm/drop_caches: root);
#          full  caches dropped, then FILLER read, so the page cache is full of other
#                data (the state after a download or a conversion job).
#   MODEL  the checkpoint directory the command reads (for `warm`).
# Environment: GSE (default target/release/gse); FILLER (default
#   $(dirname MODEL)/filler, created once: FILLER_GIB GiB of random data, default 20);
#   SETTLE_S (default 0): seconds to wait after the state is set, before gse starts. On
#   a VM whose balloon reports free pages to the host (virtio-balloon
#   VIRTIO_BALLOON_F_REPORTING), the host takes back what a drop of caches freed for
#   tens of seconds afterwards and the guest's CPU runs slower meanwhile: a cold
#   4B `init --no-base` measured 35.9-40.1 s right after dropping 20 GiB and 32.6 s
#   45 s later (docs/PERFORMANCE.md).
#
# Prints wall, user and system seconds, peak RSS, and the peaks of RssAnon and RssFile
# sampled from /proc/PID/status every 0.1 s, then gse's own summary lines.
set -euo pipefail
state=$1 model=$2
shift 2
gse=${GSE:-target/release/gse}
filler=${FILLER:-$(dirname "$model")/filler}
drop() { sync; echo 3 > /proc/sys/vm/drop_caches; }
case $state in
  warm) drop; cat "$model"/*.safetensors > /dev/null ;;
  cold) drop ;;
  full)
    if [ ! -f "$filler" ]; then
      head -c "$(( ${FILLER_GIB:-20} << 30 ))" /dev/urandom > "$filler.tmp" && mv "$filler.tmp" "$filler"
    fi
    drop
    cat "$filler" > /dev/null ;;
  *) echo "bench-page-cache: STATE is warm, cold or full, not \`$state\`" >&2; exit 2 ;;
esac
sleep "${SETTLE_S:-0}"
cached() { awk '/^Cached:/ {printf "%.1f GiB", $2 / 1048576}' /proc/meminfo; }
echo "== $state (page cache $(cached)): gse $*"
log=$(mktemp)
/usr/bin/time -v -o "$log" "$gse" "$@" > "$log.out" 2> "$log.err" &
tpid=$!
anon=0 file=0
while kill -0 "$tpid" 2>/dev/null; do
  pid=$(pgrep -P "$tpid" -n || true)
  if [ -n "$pid" ] && [ -r "/proc/$pid/status" ]; then
    read -r a f < <(awk '/^RssAnon:/ {a=$2} /^RssFile:/ {f=$2} END {print a+0, f+0}' "/proc/$pid/status" 2>/dev/null || echo "0 0")
    (( a > anon )) && anon=$a
    (( f > file )) && file=$f
  fi
  sleep 0.1
done
wait "$tpid" || { cat "$log.err" >&2; echo "bench-page-cache: gse failed" >&2; exit 1; }
field() { sed -n "s/^[[:space:]]*$1: //p" "$log"; }
printf 'wall %s  user %s s  system %s s  peak RSS %d MiB  (RssAnon %d MiB, RssFile %d MiB)\n' \
  "$(field 'Elapsed (wall clock) time (h:mm:ss or m:ss)')" "$(field 'User time (seconds)')" \
  "$(field 'System time (seconds)')" "$(( $(field 'Maximum resident set size (kbytes)') / 1024 ))" \
  "$(( anon / 1024 ))" "$(( file / 1024 ))"
grep -hE '^(initialized|worst SVD|verify|  |merged|wrote)' "$log.err" "$log.out" | head -8 || true
echo "page cache after: $(cached)"
rm -f "$log" "$log.out" "$log.err"
