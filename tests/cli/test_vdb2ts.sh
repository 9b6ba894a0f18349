#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# vdb2ts on real VDB files (vdb_tool fog sphere, a procedural colour + opacity volume) and on
# every kind of bad input: one-line error naming the file, non-zero exit, no output file.
set -euo pipefail
source "$(dirname "$0")/common.sh"
vdb2ts=$1
tsinfo=$2
mkvol=$3
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

# --- a real fit: fog sphere from vdb_tool, sparse
vdb_tool -sphere d=24 r=1 -ls2fog -write fog.vdb >/dev/null 2>&1
cp fog.vdb fog.orig
"$vdb2ts" fog.vdb fog.ts --tolerance 0.02 --stats fog.json --error-grid fog_err.vdb > table.txt 2> progress.txt
cmp -s fog.vdb fog.orig || fail "vdb2ts modified its input"
grep -q "ls2fog_sphere" table.txt || fail "summary table lacks the attribute"
grep -q "bits per active voxel" table.txt || fail "summary lacks bits per active voxel"
ls -a | grep -q '\.tmp\.' && fail "temporary file left behind"
/usr/bin/python3 - <<'PY'
import json
d = json.load(open("fog.json"))
a = d["attributes"][0]
assert a["name"] == "ls2fog_sphere" and a["samples"] > 1000, a
assert a["tolerance_reached"] and a["max_error_pct"] <= 2.0, a
assert len(a["iterations"]) >= 1 and a["iterations"][-1]["control_points"] > 0
assert d["peak_memory_mb"] > 0 and d["seconds"] > 0
assert a["coding"] == "quantised" and a["quantisation_step"] > 0, a
PY
# --lossless keeps the solved values (32-bit floats); the compact default is smaller and both
# stay within the tolerance over every sample. --fit-share is checked.
"$vdb2ts" fog.vdb fog_lossless.ts --tolerance 0.02 --lossless --stats fog_lossless.json > /dev/null 2>&1
/usr/bin/python3 - <<'PY'
import json, os
q = json.load(open("fog.json"))
l = json.load(open("fog_lossless.json"))
a = l["attributes"][0]
assert a["coding"] == "lossless" and a["quantisation_step"] == 0, a
assert a["tolerance_reached"] and a["max_error_pct"] <= 2.0, a
assert os.path.getsize("fog.ts") < os.path.getsize("fog_lossless.ts"), (os.path.getsize("fog.ts"), os.path.getsize("fog_lossless.ts"))
PY
expect_error "$vdb2ts" "--fit-share must be in (0, 1]" fog.vdb bad.ts --fit-share 1.5
[ ! -e bad.ts ] || fail "vdb2ts wrote a model after a usage error"
"$tsinfo" fog.ts > info.txt
grep -q "tolerance 2% reached" info.txt || fail "tsinfo does not show the stored fit statistics"
grep -q "grid.ls2fog_sphere.value_type = float" info.txt || fail "source value type not kept"
grep -q "grid.ls2fog_sphere.class = fog volume" info.txt || fail "source grid class not kept"
/usr/bin/python3 - <<'PY'
import pyopenvdb as vdb
grids = vdb.readAllGridMetadata("fog_err.vdb")
names = sorted(g.name for g in grids)
assert names == ["ls2fog_sphere_error", "ls2fog_sphere_error_mask"], names
PY

# --- colour + opacity, grid selection, -v settings, threads
"$mkvol" vol.vdb 24
"$vdb2ts" vol.vdb both.ts --tolerance 0.05 --max-iterations 3 -v --threads 1 > both.txt 2> both.err
grep -q "settings: tolerance 0.05" both.err || fail "-v does not print the settings"
grep -q "^Cd " both.txt && grep -q "^opacity " both.txt || fail "both attributes should be fitted"
# The procedural block is a crop, so the model keeps a voxel mask: the error grid then holds
# the fit's samples only (the source's active voxels), and its largest error is the reported one.
"$vdb2ts" vol.vdb err.ts --grids opacity --tolerance 0.05 --max-iterations 3 --stats err.json \
    --error-grid vol_err.vdb > /dev/null 2>&1
/usr/bin/python3 - <<'PY'
import json
import pyopenvdb as vdb
src = vdb.read("vol.vdb", "opacity")
err = vdb.read("vol_err.vdb", "opacity_error")
assert err.activeVoxelCount() == src.activeVoxelCount(), (err.activeVoxelCount(), src.activeVoxelCount())
lo, hi = src.evalMinMax()
rng = max(hi, src.background) - min(lo, src.background)
a = json.load(open("err.json"))["attributes"][0]
worst = 100.0 * err.evalMinMax()[1] / rng
assert abs(worst - a["max_error_pct"]) < 1e-3, (worst, a["max_error_pct"])
PY
"$vdb2ts" vol.vdb one2.ts --grids opacity --tolerance 0.05 --max-iterations 3 --threads 2 > one.txt 2>/dev/null
grep -q "^Cd " one.txt && fail "--grids opacity fitted Cd too"
"$vdb2ts" vol.vdb one1.ts --grids opacity --tolerance 0.05 --max-iterations 3 --threads 1 > /dev/null 2>&1
# Same inputs and flags, any thread count: identical model content (metadata holds the command).
# Timings, the command line and the file size (which holds both as text) are left out; the
# per-attribute figures (control points, cells, errors to 10 digits) are compared.
# (The fit statistics, timings included, are stored compressed: the attributes' byte counts
# vary with them too; their control-value bytes do not.)
strip() { "$tsinfo" "$1" --json | grep -v '"command"\|"file"\|"file_bytes"\|"sections"\|^  "bits_per_active_voxel"' |
          sed -e 's/"seconds": [0-9.e+-]*//g' -e 's/"fit_seconds": "[0-9.]*"//g' \
              -e 's/"bytes": [0-9]*//g' -e 's/"bits_per_active_voxel": [0-9.e+-]*//g'; }
strip one2.ts > a.json
strip one1.ts > b.json
grep -q '"max_error_pct"' a.json || fail "tsinfo --json lost the attribute figures"
cmp -s a.json b.json || fail "models differ between --threads 1 and 2"
# Two grids fitted at the same time or one at a time: the same models.
grep -q "fitted at the same time" both.err || fail "-v should say the two small grids are fitted at the same time"
"$vdb2ts" vol.vdb both_on.ts --tolerance 0.05 --max-iterations 3 --threads 2 --concurrent-attributes on > /dev/null 2>&1
"$vdb2ts" vol.vdb both_off.ts --tolerance 0.05 --max-iterations 3 --threads 2 --concurrent-attributes off -v \
  > /dev/null 2> off.err
grep -q "fitted one at a time" off.err || fail "--concurrent-attributes off ignored"
strip both.ts > c.json
strip both_on.ts > d.json
strip both_off.ts > e.json
grep -q '"Cd"' c.json && grep -q '"opacity"' c.json || fail "tsinfo --json lacks the two attributes"
cmp -s c.json d.json || fail "models differ between --threads 1 and 2 with the grids fitted at the same time"
cmp -s d.json e.json || fail "models differ between grids fitted at the same time and one at a time"
expect_error "$vdb2ts" "concurrent-attributes" vol.vdb bad.ts --concurrent-attributes maybe
# Materials: auto splits the procedural object (a block holding a sphere and a slab) and fits
# each material on its own; off fits one spline per attribute. Both stay within the tolerance.
grep -q "materials: .* 4 materials" both.err || fail "-v should report the 4 materials of the procedural object"
"$vdb2ts" vol.vdb mat_off.ts --tolerance 0.05 --max-iterations 3 --materials off --stats mat_off.json > /dev/null 2>&1
"$vdb2ts" vol.vdb mat_on.ts --tolerance 0.05 --max-iterations 3 --stats mat_on.json > /dev/null 2>&1
"$tsinfo" mat_on.ts | grep -q "materials        4" || fail "tsinfo does not show the materials"
"$tsinfo" mat_off.ts | grep -q "materials  " && fail "--materials off made materials"
/usr/bin/python3 - <<'PY'
import json
on, off = json.load(open("mat_on.json")), json.load(open("mat_off.json"))
assert on["materials"] == 4 and off["materials"] == 0, (on["materials"], off["materials"])
for a in on["attributes"] + off["attributes"]:
    assert a["tolerance_reached"] and a["max_error_pct"] <= 5.0, a
assert on["file_bytes"] < off["file_bytes"], (on["file_bytes"], off["file_bytes"])
PY
expect_error "$vdb2ts" "materials" vol.vdb bad.ts --materials sometimes
expect_error "$vdb2ts" "--material-jump must be in (0, 1]" vol.vdb bad.ts --material-jump 0

# --- bad input
check_bad() { # expected-substring, args...
  rm -f out.ts
  expect_error "$vdb2ts" "$@"
  [ ! -e out.ts ] || fail "vdb2ts $* left an output file"
}
check_bad "missing.vdb: cannot open" missing.vdb out.ts
head -c 3000 fog.vdb > cut.vdb
check_bad "cut.vdb: not a readable VDB file" cut.vdb out.ts
echo "not a vdb" > text.vdb
check_bad "text.vdb: not a readable VDB file" text.vdb out.ts
check_bad "no grid 'nope'" fog.vdb out.ts --grids nope
/usr/bin/python3 - <<'PY'
import pyopenvdb as vdb, math
# a bool grid only (no fittable type)
g = vdb.BoolGrid(); g.name = "labels"
acc = g.getAccessor(); acc.setValueOn((1, 2, 3), True)
vdb.write("bools.vdb", grids=[g])
# an empty float grid
e = vdb.FloatGrid(); e.name = "empty"
vdb.write("empty.vdb", grids=[e])
# NaN voxels
f = vdb.FloatGrid(); f.name = "density"; a = f.getAccessor()
for i in range(8):
    a.setValueOn((i, 0, 0), 1.0)
a.setValueOn((3, 0, 0), float("nan")); a.setValueOn((5, 0, 0), float("inf"))
vdb.write("nan.vdb", grids=[f])
# a frustum transform
h = vdb.FloatGrid(); h.name = "density"; h.getAccessor().setValueOn((1, 1, 1), 1.0)
h.transform = vdb.createFrustumTransform((0, 0, 0), (10, 10, 10), 0.5, 2.0, 0.1)
vdb.write("frustum.vdb", grids=[h])
PY
check_bad "no float, double or vec3s grid" bools.vdb out.ts
check_bad "unsupported value type bool" bools.vdb out.ts --grids labels
check_bad "grid 'empty' is empty" empty.vdb out.ts
check_bad "2 NaN/Inf voxels (first at [3,0,0])" nan.vdb out.ts
"$vdb2ts" nan.vdb out.ts --skip-nonfinite --tolerance 0.05 > /dev/null 2>&1 || fail "--skip-nonfinite should fit the finite voxels"
check_bad "non-linear" frustum.vdb out.ts
check_bad "--tolerance must be in (0, 1)" fog.vdb out.ts --tolerance 0
check_bad "--initial-cell must be a power of two" fog.vdb out.ts --initial-cell 6
check_bad "--solver-tolerance must be in (0, 100]" fog.vdb out.ts --solver-tolerance 0
check_bad "--solve-block must be >= 0" fog.vdb out.ts --solve-block -1
check_bad "cannot write" fog.vdb /nonexistent/dir/out.ts --tolerance 0.05
"$vdb2ts" --version | grep -q "vdb2ts " || fail "--version"
"$vdb2ts" -h > help.txt; grep -q -- "--smoothing" help.txt || fail "-h"
echo "vdb2ts CLI: all checks passed"
