#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# A writing tool killed (SIGKILL) at any moment (vdb2ts, ts2vdb, tsrender, tssample, vol2vdb,
# tsclassify) never leaves a half-written output: the previous
# file of that name stays byte for byte as it was, or is replaced by a complete one. Its
# temporary file (NAME.tmp.PID.N) may stay behind; the next write of NAME removes those of dead
# processes, never one of a running process.
set -euo pipefail
source "$(dirname "$0")/common.sh"
vdb2ts=$1 ts2vdb=$2 tsrender=$3 tssample=$4 vol2vdb=$5 tsclassify=$7
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

"$tssample" in.vdb 32
"$vdb2ts" in.vdb model.ts --tolerance 0.05 >/dev/null
head -c $((96 * 96 * 96)) /dev/urandom > vol.raw

valid_vdb() { /usr/bin/python3 -c "import pyopenvdb as v, sys; assert len(v.readAll(sys.argv[1])[0]) > 0" "$1" 2>/dev/null; }
valid_ts() { "$TSINFO" "$1" >/dev/null 2>&1; }
# pyopenvdb reads no Int32 grids: tsrender reads the label grid (and fails on a malformed file)
valid_labels() { "$tsrender" model.ts labels_check.ppm -res 8x8 --labels "$1" >/dev/null 2>&1 && rm -f labels_check.ppm; }
valid_ppm() { # P6 header and exactly W*H*3 bytes of pixels
  /usr/bin/python3 - "$1" <<'PY'
import sys
import re
b = open(sys.argv[1], "rb").read()
# the header's four tokens, then exactly one whitespace byte before the pixels (which may
# themselves start with bytes that look like whitespace)
m = re.match(rb"P6\s+(\d+)\s+(\d+)\s+(\d+)\s", b)
assert m
w, h = int(m.group(1)), int(m.group(2))
assert len(b) - m.end() == w * h * 3
PY
}

# check NAME VALIDATOR CMD...: kill CMD at several moments; NAME must stay the previous file or
# become a complete one; then a full run leaves no temporary file of a dead process.
check() {
  local name=$1 valid=$2; shift 2
  "$@" >/dev/null 2>&1 || fail "$* failed"
  "$valid" "$name" || fail "$name is not valid after a full run"
  for delay in 0.02 0.1 0.3 0.6 1.0 1.5; do
    local before
    before=$(sha256sum "$name" | cut -d' ' -f1)
    "$@" >/dev/null 2>&1 &
    local pid=$!
    sleep "$delay"
    kill -9 "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
    [ -e "$name" ] || fail "$name vanished after killing $1 at ${delay}s"
    if [ "$(sha256sum "$name" | cut -d' ' -f1)" != "$before" ]; then
      "$valid" "$name" || fail "$name is half-written after killing $1 at ${delay}s"
    fi
  done
  # A stale temporary file of a dead process, and one of a running process (this shell).
  echo stale > "$name.tmp.2147483000.0"
  echo live > "$name.tmp.$$.0"
  "$@" >/dev/null 2>&1 || fail "$* failed after the kills"
  "$valid" "$name" || fail "$name is not valid after the last run"
  [ ! -e "$name.tmp.2147483000.0" ] || fail "$1 left a dead process's temporary file of $name"
  [ -e "$name.tmp.$$.0" ] || fail "$1 removed a running process's temporary file"
  rm -f "$name.tmp.$$.0"
  ls -a | grep -q "^$name\.tmp\." && fail "temporary files of $name left: $(ls -a | grep "^$name\.tmp\.")"
  return 0
}

export TSINFO=$6
check out.ts valid_ts "$vdb2ts" in.vdb out.ts --tolerance 0.02
check out.vdb valid_vdb "$ts2vdb" model.ts out.vdb --scale 3
check img.ppm valid_ppm "$tsrender" model.ts img.ppm -res 320x240
check sample.vdb valid_vdb "$tssample" sample.vdb 96
check vol.vdb valid_vdb "$vol2vdb" vol.raw vol.vdb --dims 96,96,96 --type uint8
check labels.vdb valid_labels "$tsclassify" sample.vdb labels.vdb --feature "a:0.05:1:48,48,48"
echo "interrupted writes: ok"
