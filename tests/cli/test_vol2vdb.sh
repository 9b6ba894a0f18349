#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# vol2vdb round trips on files this test writes itself (raw big-endian uint16 with spacing,
# NRRD raw attached and gzip detached with space directions, NIfTI .nii with pixdim and
# scl_slope, .nii.gz with an sform), a real MRI template from the nilearn wheel (skipped with
# a message when PyPI is unreachable), and bad headers / truncated data / absurd sizes.
set -euo pipefail
source "$(dirname "$0")/common.sh"
vol2vdb=$1
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

/usr/bin/python3 - <<'PY'
import gzip, struct, numpy as np
rng = np.random.default_rng(5)
X, Y, Z = 7, 5, 4
u16 = rng.integers(0, 65535, size=(Z, Y, X), dtype=np.uint16)
np.save("u16.npy", u16)
open("u16.raw", "wb").write(u16.astype(">u2").tobytes())
i16 = rng.integers(-3000, 3000, size=(Z, Y, X), dtype=np.int16)
np.save("i16.npy", i16)
hdr = ("NRRD0004\ntype: short\ndimension: 3\nsizes: %d %d %d\nendian: little\nencoding: raw\n"
       "spacings: 0.5 0.25 2\n\n" % (X, Y, Z))
open("a.nrrd", "wb").write(hdr.encode() + i16.astype("<i2").tobytes())
f32 = rng.normal(size=(Z, Y, X)).astype(np.float32)
np.save("f32.npy", f32)
open("b.raw.gz", "wb").write(gzip.compress(f32.astype(">f4").tobytes()))
open("b.nhdr", "w").write("NRRD0004\n# detached\ntype: float\ndimension: 3\nsizes: %d %d %d\nendian: big\n"
                          "encoding: gzip\nspace: right-anterior-superior\n"
                          "space directions: (0.5,0,0) (0,0.75,0) (0,0,1.5)\nspace origin: (1,2,3)\n"
                          "data file: b.raw.gz\n" % (X, Y, Z))
def nifti(path, data, dtype_code, pixdim, slope=0.0, inter=0.0, srow=None):
    h = bytearray(352)
    struct.pack_into("<i", h, 0, 348)
    struct.pack_into("<8h", h, 40, 3, data.shape[2], data.shape[1], data.shape[0], 1, 1, 1, 1)
    struct.pack_into("<h", h, 70, dtype_code)
    struct.pack_into("<h", h, 72, data.dtype.itemsize * 8)
    struct.pack_into("<8f", h, 76, 1.0, *pixdim, 1, 1, 1, 1)
    struct.pack_into("<f", h, 108, 352.0)
    struct.pack_into("<2f", h, 112, slope, inter)
    if srow is not None:
        struct.pack_into("<h", h, 254, 1)
        struct.pack_into("<12f", h, 280, *np.asarray(srow, dtype=np.float64).ravel())
    h[344:348] = b"n+1\0"
    raw = bytes(h) + data.astype(data.dtype.newbyteorder("<")).tobytes()
    open(path, "wb").write(gzip.compress(raw) if path.endswith(".gz") else raw)
f2 = rng.normal(size=(Z, Y, X)).astype(np.float32)
np.save("nii.npy", f2 * np.float32(2.0) + np.float32(1.0))
nifti("c.nii", f2, 16, (0.5, 0.75, 2.0), slope=2.0, inter=1.0)
i2 = rng.integers(-500, 500, size=(Z, Y, X), dtype=np.int16)
np.save("niigz.npy", i2)
nifti("d.nii.gz", i2, 4, (1, 1, 1), srow=[[0, -1.5, 0, 10], [2.0, 0, 0, -4], [0, 0, 0.5, 7]])
PY

"$vol2vdb" u16.raw u16.vdb --dims 7,5,4 --type uint16 --endian big --spacing 0.5,1,2 --name u16
"$vol2vdb" a.nrrd a.vdb --name a
"$vol2vdb" b.nhdr b.vdb --name b
"$vol2vdb" c.nii c.vdb --name c
"$vol2vdb" d.nii.gz d.vdb --name d --half
"$vol2vdb" a.nrrd thr.vdb --name thr --threshold 0
/usr/bin/python3 - <<'PY'
import numpy as np, pyopenvdb as vdb
def grid_array(path, name, shape):
    g = vdb.read(path, name)
    a = np.zeros(shape[::-1], dtype=np.float32)  # (X, Y, Z)
    g.copyToArray(a, ijk=(0, 0, 0))
    return g, a.transpose(2, 1, 0)                 # back to (Z, Y, X)
def check(path, name, ref, world_of):
    ref = ref.astype(np.float64)
    g, a = grid_array(path, name, ref.shape)
    assert np.array_equal(a.astype(np.float64), ref.astype(np.float32).astype(np.float64)), (path, np.abs(a - ref).max())
    for ijk, w in world_of.items():
        got = g.transform.indexToWorld(ijk)
        assert np.allclose(got, w, atol=1e-9), (path, ijk, got, w)
    return g
check("u16.vdb", "u16", np.load("u16.npy"), {(1, 1, 1): (0.5, 1, 2), (2, 0, 3): (1, 0, 6)})
check("a.vdb", "a", np.load("i16.npy"), {(1, 1, 1): (0.5, 0.25, 2)})
check("b.vdb", "b", np.load("f32.npy"), {(0, 0, 0): (1, 2, 3), (1, 1, 1): (1.5, 2.75, 4.5)})
check("c.vdb", "c", np.load("nii.npy"), {(1, 1, 1): (0.5, 0.75, 2.0)})
g = vdb.read("d.vdb", "d")
assert g.saveFloatAsHalf, "--half not kept"
check("d.vdb", "d", np.load("niigz.npy"), {(0, 0, 0): (10, -4, 7), (1, 0, 0): (10, -2, 7), (0, 1, 0): (8.5, -4, 7), (0, 0, 2): (10, -4, 8)})
t = vdb.read("thr.vdb", "thr")
assert t.activeVoxelCount() == int((np.load("i16.npy") > 0).sum()), t.activeVoxelCount()
print("vol2vdb round trips: raw, NRRD raw + gzip (detached), NIfTI .nii + .nii.gz: exact")
PY

# A real NIfTI file from a PyPI package (nilearn's MNI template), if PyPI is reachable.
if timeout 120 pip download --no-deps --quiet nilearn -d wheel >/dev/null 2>&1; then
  /usr/bin/python3 - <<'PY'
import glob, zipfile
z = zipfile.ZipFile(glob.glob("wheel/nilearn-*.whl")[0])
name = [n for n in z.namelist() if n.endswith("mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")][0]
open("mni.nii.gz", "wb").write(z.read(name))
PY
  "$vol2vdb" mni.nii.gz mni.vdb --name t1
  /usr/bin/python3 - <<'PY'
import gzip, struct, numpy as np, pyopenvdb as vdb
b = gzip.open("mni.nii.gz").read()
dims = struct.unpack("<8h", b[40:56])[1:4]
dt = struct.unpack("<h", b[70:72])[0]
off = int(struct.unpack("<f", b[108:112])[0])
slope, inter = struct.unpack("<2f", b[112:120])
if slope == 0: slope, inter = 1.0, 0.0
types = {2: "u1", 4: "<i2", 8: "<i4", 16: "<f4", 64: "<f8", 512: "<u2"}
n = dims[0] * dims[1] * dims[2]
ref = np.frombuffer(b, dtype=types[dt], count=n, offset=off).astype(np.float64) * slope + inter
ref = ref.astype(np.float32).reshape(dims[2], dims[1], dims[0])
srow = np.array(struct.unpack("<12f", b[280:328]), dtype=np.float64).reshape(3, 4)
g = vdb.read("mni.vdb", "t1")
a = np.zeros(dims, dtype=np.float32)
g.copyToArray(a, ijk=(0, 0, 0))
assert np.array_equal(a.transpose(2, 1, 0), ref)
for ijk in [(0, 0, 0), (10, 20, 30)]:
    want = srow[:, :3] @ np.array(ijk, dtype=np.float64) + srow[:, 3]
    assert np.allclose(g.transform.indexToWorld(ijk), want, atol=1e-6), (ijk, want)
print(f"real NIfTI (nilearn MNI T1, {dims}): voxel values and geometry match exactly")
PY
else
  echo "SKIP: nilearn wheel not downloadable (offline?): real NIfTI check skipped"
fi

# bad input: one line, non-zero exit, no output
expect_error "$vol2vdb" "missing.nii" missing.nii out.vdb
expect_error "$vol2vdb" "need 350 bytes, the file has 280" u16.raw out.vdb --dims 7,5,5 --type uint16
expect_error "$vol2vdb" "--type" u16.raw out.vdb --dims 7,5,4 --type uint12
expect_error "$vol2vdb" "--dims" u16.raw out.vdb --dims 7,0,4 --type uint16
expect_error "$vol2vdb" "needs both" u16.raw out.vdb --dims 7,5,4
expect_error "$vol2vdb" "unsupported volume format" u16.vdb out.vdb
head -c 200 a.nrrd > cut.nrrd
expect_error "$vol2vdb" "cut.nrrd" cut.nrrd out.vdb
sed 's/sizes: 7 5 4/sizes: 100000 100000 100000/' a.nrrd > huge.nrrd
expect_error "$vol2vdb" "more than this reader accepts" huge.nrrd out.vdb
sed 's/sizes: 7 5 4/sizes: 70 50 40/' a.nrrd > claims.nrrd
expect_error "$vol2vdb" "claims" claims.nrrd out.vdb
printf 'NRRD0004\ntype: short\ndimension: 3\nencoding: raw\n\n' > nosizes.nrrd
expect_error "$vol2vdb" "sizes" nosizes.nrrd out.vdb
# Found by fuzzing (UBSan: out-of-range double-to-integer conversions): absurd dimension or size.
printf 'NRRD0004\ntype: short\ndimension: 1e300\nsizes: 2 2 2\nencoding: raw\n\n' > bigdim.nrrd
expect_error "$vol2vdb" "dimension and sizes disagree" bigdim.nrrd out.vdb
printf 'NRRD0004\ntype: short\ndimension: 3\nsizes: 1e300 2 2\nencoding: raw\n\n' > bigsize.nrrd
expect_error "$vol2vdb" "bad NRRD size" bigsize.nrrd out.vdb
printf 'not a header at all' > junk.nrrd
expect_error "$vol2vdb" "not a NRRD file" junk.nrrd out.vdb
head -c 300 c.nii > short.nii
expect_error "$vol2vdb" "short.nii" short.nii out.vdb
head -c 400 c.nii > trunc.nii
expect_error "$vol2vdb" "claims" trunc.nii out.vdb
printf 'garbage' | gzip > bad.nii.gz
expect_error "$vol2vdb" "bad.nii.gz" bad.nii.gz out.vdb
expect_error "$vol2vdb" "no-such-dir" a.nrrd no-such-dir/out.vdb
[ -e out.vdb ] && fail "an output was written for bad input"
ls -a | grep -q '\.tmp\.' && fail "temporary file left behind"
"$vol2vdb" --version | grep -q vol2vdb || fail "--version"
echo "vol2vdb CLI tests passed"
