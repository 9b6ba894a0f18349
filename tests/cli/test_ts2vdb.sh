#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# ts2vdb on a fitted fog sphere and the procedural colour + opacity sample: --like reproduces
# the source topology and (recomputed independently in Python) the errors vdb2ts reported,
# --error-against reports exactly vdb2ts's figures, --scale/--voxel-size/--gradient write
# what they say; bad input gives one line, non-zero exit and no output.
set -euo pipefail
source "$(dirname "$0")/common.sh"
ts2vdb=$1
vdb2ts=$2
tssample=$3
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

vdb_tool -sphere d=32 r=1 -ls2fog -write fog.vdb >/dev/null 2>&1
"$vdb2ts" fog.vdb fog.ts --stats fog.json >/dev/null 2>&1
cp fog.ts fog.orig
"$ts2vdb" fog.ts like.vdb --like fog.vdb --error-against fog.vdb > report.txt
cmp -s fog.ts fog.orig || fail "ts2vdb modified its input"
ls -a | grep -q '\.tmp\.' && fail "temporary file left behind"
/usr/bin/python3 - <<'PY'
import json, re
import pyopenvdb as vdb
stats = json.load(open("fog.json"))["attributes"][0]
line = open("report.txt").read()
m = re.search(r"max error ([0-9.]+)%, mean error ([0-9.]+)%", line)
assert m, line
mx, mean = float(m.group(1)), float(m.group(2))
# --error-against uses vdb2ts's sample definition: the same figures.
assert abs(mx - stats["max_error_pct"]) <= 1e-3 * stats["max_error_pct"] + 1e-6, (mx, stats)
assert abs(mean - stats["mean_error_pct"]) <= 1e-3 * stats["mean_error_pct"] + 1e-7, (mean, stats)
# Independent recomputation from the baked grid at the source's active voxels.
src = vdb.read("fog.vdb", "ls2fog_sphere")
grids = {g.name: g for g in vdb.readAll("like.vdb")[0]}
baked, err = grids["ls2fog_sphere"], grids["ls2fog_sphere_error"]
assert baked.activeVoxelCount() == src.activeVoxelCount(), (baked.activeVoxelCount(), src.activeVoxelCount())
assert baked.transform.voxelSize() == src.transform.voxelSize()
sa, ba, ea = src.getConstAccessor(), baked.getConstAccessor(), err.getConstAccessor()
worst = 0.0
n = 0
for item in src.citerOnValues():
    ijk = item.min
    assert ba.isValueOn(ijk), ijk
    d = abs(ba.getValue(ijk) - item.value)
    assert abs(d - ea.getValue(ijk)) <= 2e-6, (ijk, d, ea.getValue(ijk))
    worst = max(worst, d)
    n += 1
rng = stats["value_max"] - stats["value_min"]
assert 100 * worst / rng <= stats["max_error_pct"] + 1e-4, (worst, stats)
assert 100 * worst / rng >= 0.2 * stats["max_error_pct"], (worst, stats)  # a real fit error, not zero
print(f"like: {n} voxels, max |baked - source| {100 * worst / rng:.4f}% (vdb2ts max over its samples {stats['max_error_pct']:.4f}%)")
PY

# twice the resolution, with the gradient
"$ts2vdb" fog.ts up.vdb --scale 2 --gradient
/usr/bin/python3 - <<'PY'
import pyopenvdb as vdb
src = vdb.read("fog.vdb", "ls2fog_sphere")
g = {x.name: x for x in vdb.readAll("up.vdb")[0]}
up, grad = g["ls2fog_sphere"], g["ls2fog_sphere_gradient"]
assert abs(up.transform.voxelSize()[0] - src.transform.voxelSize()[0] / 2) < 1e-9
assert up.gridClass == src.gridClass
ratio = up.activeVoxelCount() / src.activeVoxelCount()
assert 4 < ratio < 16, ratio
# the gradient of a fog sphere points inwards: density rises toward the centre
acc, gacc = up.getConstAccessor(), grad.getConstAccessor()
checked = 0
for item in up.citerOnValues():
    if 0.2 < item.value < 0.8:
        w = up.transform.indexToWorld(item.min)
        gw = gacc.getValue(item.min)
        assert sum(a * b for a, b in zip(w, gw)) < 0, (item.min, w, gw)
        checked += 1
        if checked > 200: break
assert checked > 50
PY
"$ts2vdb" fog.ts vs.vdb --voxel-size 0.02
/usr/bin/python3 -c "
import pyopenvdb as vdb
g = vdb.read('vs.vdb', 'ls2fog_sphere'); assert abs(g.transform.voxelSize()[0] - 0.02) < 1e-9, g.transform.voxelSize()"

# colour + opacity: one grid per attribute, vec3 stays vec3
"$tssample" het.vdb 16 >/dev/null
"$vdb2ts" het.vdb het.ts >/dev/null 2>&1
"$ts2vdb" het.ts het_out.vdb --attributes Cd
/usr/bin/python3 -c "
import pyopenvdb as vdb
gs = vdb.readAll('het_out.vdb')[0]; assert [g.name for g in gs] == ['Cd'], [g.name for g in gs]
assert gs[0].valueTypeName == 'vec3s', gs[0].valueTypeName"

# bad input
expect_error "$ts2vdb" "missing.ts" missing.ts out.vdb
printf 'junk' > junk.ts
expect_error "$ts2vdb" "junk.ts" junk.ts out.vdb
expect_error "$ts2vdb" "nope" fog.ts out.vdb --attributes nope
expect_error "$ts2vdb" "missing.vdb" fog.ts out.vdb --like missing.vdb
expect_error "$ts2vdb" "--scale" fog.ts out.vdb --scale -2
expect_error "$ts2vdb" "excludes" fog.ts out.vdb --scale 2 --voxel-size 0.1
expect_error "$ts2vdb" "no-such-dir" fog.ts no-such-dir/out.vdb
[ -e out.vdb ] && fail "an output was written for bad input"
"$ts2vdb" --version | grep -q ts2vdb || fail "--version"
echo "ts2vdb CLI tests passed"
