#!/usr/bin/env bash
# Print the path of a Chromium that runs headless (the last line of stdout), installing
# Debian's `chromium` package first when none is on PATH. The report test
# (tests/it/report.rs) runs it, as the torch tests run scripts/python-env.sh: a machine
# that can neither find nor install one fails the test, it never skips.
#   GSE_CHROMIUM=EXE   use EXE
set -euo pipefail
die() { echo "chromium.sh: error: $*" >&2; exit 1; }

find_one() {
  for c in "${GSE_CHROMIUM:-}" chromium chromium-browser google-chrome; do
    [[ -n "$c" ]] && command -v "$c" && return 0
  done
  return 1
}

if path=$(find_one); then
  echo "$path"
  exit 0
fi
command -v apt-get >/dev/null || die "no chromium on PATH and no apt-get to install Debian's \`chromium\` (set GSE_CHROMIUM)"
as_root=()
if [[ $(id -u) -ne 0 ]]; then
  sudo -n true 2>/dev/null \
    || die "no chromium on PATH; installing Debian's \`chromium\` needs root or passwordless sudo (or set GSE_CHROMIUM)"
  as_root=(sudo -n)
fi
# One install at a time (parallel test runs share the machine).
mkdir -p "$HOME/.cache/gse"
exec 9>>"$HOME/.cache/gse/chromium-install.lock"
flock 9
if ! path=$(find_one); then
  echo "chromium.sh: installing Debian's chromium package" >&2
  export DEBIAN_FRONTEND=noninteractive
  "${as_root[@]}" apt-get update -q >&2 || die "apt-get update failed"
  "${as_root[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium fonts-dejavu-core >&2 \
    || die "apt-get install chromium failed"
  path=$(find_one) || die "chromium is still not on PATH after the install"
fi
echo "$path"
