#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# tsinfo on a real sample model (from a vdb_tool fog sphere) and on bad input.
set -euo pipefail
source "$(dirname "$0")/common.sh"
tsinfo=$1
vdb2ts=$2
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

vdb_tool -sphere d=24 r=1 -ls2fog -write sphere.vdb >/dev/null
cp sphere.vdb sphere.orig
"$vdb2ts" sphere.vdb model.ts --tolerance 0.05 > /dev/null 2>&1
cmp -s sphere.vdb sphere.orig || fail "vdb2ts modified its input"
[ -s model.ts ] || fail "no model written"
ls -a | grep -q '\.tmp\.' && fail "temporary file left behind"

out=$("$tsinfo" model.ts)
for key in "format version   3" "voxel mask" "coding         quantised" "bits per control point" "domain (index)" "domain (world)" "active blocks" "bits/active vox" \
           "attribute 'ls2fog_sphere' (float)" "control points" "meta command" "tolerance 5% reached"; do
  grep -qF "$key" <<<"$out" || fail "tsinfo output lacks '$key'"
done
"$tsinfo" model.ts --json > info.json
/usr/bin/python3 - info.json <<'PY'
import json, sys, os
d = json.load(open(sys.argv[1]))
assert d["format_version"] == 3 and d["partial_blocks"] == 0  # a fog rim: no voxel mask
assert d["file_bytes"] == os.path.getsize("model.ts")
assert sum(s["bytes"] for s in d["sections"]) + 12 == d["file_bytes"]
a = d["attributes"][0]
assert a["coding"] == "quantised" and 0 < a["quantisation_step_pct"] < 20, a
assert a["structure_bytes"] + a["value_bytes"] < a["bytes"] <= d["file_bytes"]
assert abs(a["bits_per_active_voxel"] - 8 * a["bytes"] / d["active_voxels"]) < 1e-6
assert a["name"] == "ls2fog_sphere" and a["type"] == "float" and a["control_points"] > 100
assert a["fit"]["tolerance_reached"] and a["fit"]["max_error_pct"] <= 5
assert abs(d["bits_per_active_voxel"] - 8 * d["file_bytes"] / d["active_voxels"]) < 1e-6
assert a["elements"] is None and a["rational_elements"] is None  # nothing extracted without --elements
PY
# --elements extracts the cells and counts their Bezier elements.
grep -q "elements" <<<"$out" && fail "tsinfo counted elements without --elements"
"$tsinfo" model.ts --elements | grep -qE "cells [0-9]+, elements [0-9]+ \([0-9]+ rational\)" ||
  fail "tsinfo --elements lacks the element counts"
"$tsinfo" model.ts --json --elements > elements.json
/usr/bin/python3 - info.json elements.json <<'PY'
import json, sys
a = json.load(open(sys.argv[1]))["attributes"][0]
b = json.load(open(sys.argv[2]))["attributes"][0]
assert b["cells"] == a["cells"] <= b["elements"] and 0 <= b["rational_elements"] <= b["elements"], b
assert {k: v for k, v in a.items() if "elements" not in k} == {k: v for k, v in b.items() if "elements" not in k}
PY

check_bad() { # expected-substring, args...
  expect_error "$tsinfo" "$@"
  [ ! -s stdout.txt ] || fail "tsinfo $* printed to stdout on error"
}
check_bad "sphere.vdb: not a tsvdb model" sphere.vdb
check_bad "missing.ts: cannot open" missing.ts
head -c 100 model.ts > cut.ts
check_bad "cut.ts: " cut.ts
cp model.ts flip.ts
printf '\xff' | dd of=flip.ts bs=1 seek=200 conv=notrunc status=none
check_bad "flip.ts: " flip.ts
check_bad "required" 
check_bad "bogus" model.ts --bogus

"$tsinfo" --version | grep -q "tsinfo " || fail "--version"
"$tsinfo" -h > help.txt; grep -q "Usage" help.txt || fail "-h"
echo "tsinfo CLI: all checks passed"
