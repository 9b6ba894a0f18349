#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# tsclassify on a .vdb phantom and on its fitted .ts model (JSON label counts against the
# known features), tsrender --labels, and bad input.
set -euo pipefail
source "$(dirname "$0")/common.sh"
tsclassify=$1
vdb2ts=$2
tsrender=$3
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

/usr/bin/python3 - <<'PY'
import numpy as np, pyopenvdb as vdb
n = 40
x, y, z = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
s = lambda t: 1 / (1 + np.exp(-t / 0.6))
r = np.sqrt((x - 15) ** 2 + (y - 20) ** 2 + (z - 20) ** 2)
v = s(10 - r) + s(4 - r) + s(x - 28.5) * s(36.5 - x) * s(y - 12.5) * s(27.5 - y) * s(z - 12.5) * s(27.5 - z)
g = vdb.FloatGrid()
g.copyFromArray(v.astype(np.float32), ijk=(0, 0, 0), tolerance=1e-3)
g.name = "density"
g.gridClass = vdb.GridClass.FOG_VOLUME
vdb.write("ph.vdb", grids=[g])
PY
feat=(--feature "organ:0.5:2.6:15,20,28" --feature "core:1.5:2.6:15,20,20" --feature "box:0.5:1.5:32,20,20")
"$tsclassify" ph.vdb labels.vdb "${feat[@]}" --summary sum.json > out.json
cmp -s out.json sum.json || fail "stdout and --summary differ"
/usr/bin/python3 - <<'PY'
import json, math
d = json.load(open("sum.json"))
L = {l["name"]: l for l in d["labels"]}
assert [l["label"] for l in d["labels"]] == [1, 2, 3]
core = 4 / 3 * math.pi * 4 ** 3
organ = 4 / 3 * math.pi * 10 ** 3 - core
box = 8 * 15 * 15
for name, want in (("core", core), ("organ", organ), ("box", box)):
    got = L[name]["voxels"]
    assert abs(got - want) <= 0.12 * want, (name, got, want)
assert d["overlap_voxels"] > 0
print("labels:", {k: v["voxels"] for k, v in L.items()})
PY
# a missed feature (seed in empty space) is reported, and recovered with another seed
"$tsclassify" ph.vdb l2.vdb --feature "box:0.5:1.5:2,2,2" > miss.json 2> miss.err
grep -q "warning: feature 'box': seed" miss.err || fail "rejected seed not reported"
/usr/bin/python3 -c "import json; d=json.load(open('miss.json')); assert d['labels'][0]['voxels'] == 0"
"$tsclassify" ph.vdb l2.vdb --feature "box:0.5:1.5:2,2,2;32,20,20" > rec.json 2>/dev/null
/usr/bin/python3 -c "import json; d=json.load(open('rec.json')); assert d['labels'][0]['voxels'] > 1500, d"

# from a fitted model, and rendered by label
"$vdb2ts" ph.vdb ph.ts >/dev/null 2>&1
"$tsclassify" ph.ts mlabels.vdb "${feat[@]}" > model.json
/usr/bin/python3 - <<'PY'
import json
a = {l["name"]: l["voxels"] for l in json.load(open("sum.json"))["labels"]}
b = {l["name"]: l["voxels"] for l in json.load(open("model.json"))["labels"]}
for k in a: assert abs(a[k] - b[k]) <= 0.05 * a[k], (k, a[k], b[k])
PY
"$tsrender" ph.ts plain.exr -res 64x48 -translate 20,20,90 --stats plain.json
"$tsrender" ph.ts lab.exr -res 64x48 -translate 20,20,90 --labels mlabels.vdb --palette "1,0,0;0,1,0;0,0,1"
[ -s lab.exr ] || fail "no labelled render"

expect_error "$tsclassify" "missing.vdb" missing.vdb out.vdb --feature "a:0:1:0,0,0"
expect_error "$tsclassify" "--feature" ph.vdb out.vdb --feature "a:1:0:0,0,0"
expect_error "$tsclassify" "nope" ph.vdb out.vdb --grid nope --feature "a:0:1:0,0,0"
expect_error "$tsrender" "no Int32 label grid" ph.ts out.exr --labels ph.vdb
expect_error "$tsrender" "--palette" ph.ts out.exr --labels mlabels.vdb --palette "1,0"
[ -e out.vdb ] && fail "output written for bad input"
[ -e out.exr ] && fail "output written for bad input"
echo "tsclassify CLI tests passed"
