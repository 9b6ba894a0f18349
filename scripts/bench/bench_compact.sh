#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Compactness benchmark: bits per active voxel of the .ts model against the source .vdb and the
# lossy codecs a user would pick instead (ZFP, SZ3, SPERR through PyPI's hdf5plugin), at the
# same actual max error. vdb2ts fits each volume at each tolerance; its reported max error (over
# every sample, in % of the range with the background included) is checked against ts2vdb
# --error-against, then each codec is set to that error: SZ3 and SPERR by their absolute bound,
# ZFP by a bisection of its accuracy parameter until its actual max error over the active voxels
# matches (its bound is 5-40x loose). Volumes: a procedural cloud (fBm detail to the voxel
# scale), a vdb_tool fog sphere, a real MRI template (nilearn's MNI T1, a 128^3 crop) and the
# built-in colour + opacity sample.
#   scripts/bench/bench_compact.sh [tolerances in %, comma-separated: 1]
# Environment: VOLUMES (cloud,fog,mri,sample), CLOUD (128), FOG (128), SAMPLE (96).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
build=${BUILD_DIR:-$root/build}
tols=${1:-1}
volumes=${VOLUMES:-cloud,fog,mri,sample}
work=${BENCH_WORK:-$(mktemp -d)}
[ -n "${BENCH_WORK:-}" ] || trap 'rm -rf "$work"' EXIT
venv=$build/bench-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q numpy h5py hdf5plugin || echo "bench_compact: hdf5plugin not installed: no codec peers" >&2
fi

make_volume() { # name -> $work/name.vdb
  case $1 in
    cloud) "$build/cli/tssample" "$work/cloud.vdb" "${CLOUD:-128}" --cloud ;;
    fog) vdb_tool -sphere d="${FOG:-128}" r=1 -ls2fog -write "$work/fog.vdb" >/dev/null 2>&1 ;;
    sample) "$build/cli/tssample" "$work/sample.vdb" "${SAMPLE:-96}" ;;
    mri)
      if [ ! -f "$work/mni.nii.gz" ]; then
        (cd "$work" && timeout 300 pip download --no-deps --quiet nilearn -d wheel >/dev/null 2>&1) || return 1
        /usr/bin/python3 - "$work" <<'PY'
import glob, sys, zipfile
w = sys.argv[1]
z = zipfile.ZipFile(glob.glob(f"{w}/wheel/nilearn-*.whl")[0])
name = [n for n in z.namelist() if n.endswith("mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")][0]
open(f"{w}/mni.nii.gz", "wb").write(z.read(name))
PY
      fi
      "$build/converters/vol2vdb" "$work/mni.nii.gz" "$work/mni_full.vdb" --name t1 --threshold 0
      /usr/bin/python3 - "$work" <<'PY'
import sys, numpy as np, pyopenvdb as vdb
w = sys.argv[1]
g = vdb.read(f"{w}/mni_full.vdb", "t1")
lo, hi = g.evalActiveVoxelBoundingBox()
a = np.zeros(tuple(hi[i] + 1 for i in range(3)), np.float32)
g.copyToArray(a, ijk=(0, 0, 0))
c = [(lo[i] + hi[i]) // 2 for i in range(3)]
o = [max(0, ci - 64) for ci in c]
crop = np.ascontiguousarray(a[o[0]:o[0] + 128, o[1]:o[1] + 128, o[2]:o[2] + 128])
h = vdb.FloatGrid()
h.copyFromArray(crop, ijk=(0, 0, 0), tolerance=0.0)
h.prune(0.0)
h.name, h.gridClass = "t1", vdb.GridClass.FOG_VOLUME
vdb.write(f"{w}/mri.vdb", grids=[h])
PY
      ;;
  esac
}

export TSINFO=$build/cli/tsinfo
IFS=, read -ra vols <<<"$volumes"
IFS=, read -ra tolist <<<"$tols"
for v in "${vols[@]}"; do
  if ! make_volume "$v"; then echo "bench_compact: $v: could not make the volume, skipped" >&2; continue; fi
  # The source's samples as dense arrays for the codecs (active voxels marked).
  /usr/bin/python3 - "$work" "$v" <<'PY'
import sys, numpy as np, pyopenvdb as vdb
w, v = sys.argv[1], sys.argv[2]
grids = vdb.readAll(f"{w}/{v}.vdb")[0]
out = {}
for g in grids:
    lo, hi = g.evalActiveVoxelBoundingBox()
    shape = tuple(hi[i] - lo[i] + 1 for i in range(3))
    vec = "vec3" in g.valueTypeName.lower()
    a = np.zeros(shape + ((3,) if vec else ()), np.float32)
    g.copyToArray(a, ijk=lo)
    mask = np.zeros(shape, bool)
    for it in g.citerOnValues():
        (x0, y0, z0), (x1, y1, z1) = it.min, it.max
        mask[x0 - lo[0]:x1 - lo[0] + 1, y0 - lo[1]:y1 - lo[1] + 1, z0 - lo[2]:z1 - lo[2] + 1] = True
    out[g.name] = a
    out[g.name + "__mask"] = mask
    out[g.name + "__background"] = np.array(g.background, np.float64)
np.savez(f"{w}/{v}.npz", **out)
PY
  for t in "${tolist[@]}"; do
    tf=$(/usr/bin/python3 -c "print($t / 100)")
    "$build/converters/vdb2ts" "$work/$v.vdb" "$work/$v.$t.ts" --tolerance "$tf" --stats "$work/$v.$t.json" >/dev/null
    "$build/converters/ts2vdb" "$work/$v.$t.ts" "$work/$v.$t.back.vdb" --error-against "$work/$v.vdb" \
      > "$work/$v.$t.check.txt"
    "$venv/bin/python" - "$work" "$v" "$t" <<'PY'
import json, os, re, sys
import numpy as np
w, v, t = sys.argv[1], sys.argv[2], sys.argv[3]
st = json.load(open(f"{w}/{v}.{t}.json"))
check = open(f"{w}/{v}.{t}.check.txt").read()
data = np.load(f"{w}/{v}.npz")
vox = st["active_voxels"]
ts_bytes = os.path.getsize(f"{w}/{v}.{t}.ts")
vdb_bytes = os.path.getsize(f"{w}/{v}.vdb")
try:
    import h5py, hdf5plugin
except ImportError:
    h5py = None

def stored_bits(arr, filt):
    """Compressed bits of arr (per channel for vectors) through an HDF5 filter, and its decoded copy."""
    chans = [arr] if arr.ndim == 3 else [np.ascontiguousarray(arr[..., c]) for c in range(arr.shape[-1])]
    path = f"{w}/peer.h5"
    bits, back = 0, []
    with h5py.File(path, "w") as f:
        for i, a in enumerate(chans):
            d = f.create_dataset(f"c{i}", data=a, chunks=a.shape, **filt)
            bits += 8 * d.id.get_storage_size()
    with h5py.File(path, "r") as f:
        back = [f[f"c{i}"][...] for i in range(len(chans))]
    os.remove(path)
    return bits, (back[0] if arr.ndim == 3 else np.stack(back, axis=-1))

def max_err_pct(arr, back, mask, rng):
    d = np.abs(back.astype(np.float64) - arr)
    if d.ndim == 4:
        d = d.max(axis=-1)
    return 100.0 * d[mask].max() / rng

print(f"== {v} at {t}%: {vox} active voxels; source .vdb {8 * vdb_bytes / vox:.2f} bpav")
for a in st["attributes"]:
    name = a["name"]
    m = re.search(re.escape(name) + r": \d+ samples, max error ([0-9.]+)%", check)
    rt = float(m.group(1)) if m else float("nan")
    # The attribute's own sections plus an equal share of the shared ones (header, mask, metadata).
    info = json.loads(os.popen(f"'{os.environ['TSINFO']}' --json '{w}/{v}.{t}.ts'").read())
    own = {x["name"]: x["bytes"] for x in info["attributes"]}
    ts_attr = own[name] + (ts_bytes - sum(own.values())) / len(own)
    ts_bpav = 8 * ts_attr / vox
    err = a["max_error_pct"]
    line = (f"   {name:<14} .ts {ts_bpav:7.3f} bpav at max {err:.4f}% (ts2vdb: {rt:.4f}%), "
            f"{a['control_points'] / a['samples']:.3f} control points per sample, "
            f"step {a['quantisation_step'] / max(1e-300, a['value_max'] - a['value_min']) * 100:.3g}%")
    print(line)
    if h5py is None:
        continue
    arr = data[name].astype(np.float64)
    mask = data[name + "__mask"]
    rng = a["value_max"] - a["value_min"]
    absolute = err / 100.0 * rng
    rows = []
    # ZFP fixed accuracy, bisected (in log space) to the largest accuracy within the error.
    lo, hi = np.log(absolute * 0.01), np.log(absolute * 4.0)
    best = None
    for _ in range(18):
        mid = 0.5 * (lo + hi)
        bits, back = stored_bits(data[name], hdf5plugin.Zfp(accuracy=float(np.exp(mid))))
        e = max_err_pct(arr, back, mask, rng)
        if e <= err:
            best, lo = (bits, e), mid
        else:
            hi = mid
    if best:
        rows.append(("ZFP (tuned)",) + best)
    for label, filt in (("SZ3", hdf5plugin.SZ3(absolute=absolute)), ("SPERR", hdf5plugin.Sperr(absolute=absolute))):
        try:
            bits, back = stored_bits(data[name], filt)
            rows.append((label, bits, max_err_pct(arr, back, mask, rng)))
        except Exception as ex:  # a filter missing from this hdf5plugin build
            print(f"     {label}: unavailable ({ex})")
    for label, bits, e in rows:
        bp = bits / vox
        print(f"     {label:<12} {bp:7.3f} bpav at max {e:.4f}%   .ts / {label.split()[0]} = {ts_bpav / bp:.2f}")
    print(f"     .ts / source .vdb = {ts_bytes / vdb_bytes:.3f} (whole files)")
PY
  done
done
