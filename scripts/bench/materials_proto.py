#!/usr/bin/env python3
# SPDX-License-Identifier: Apache-2.0
"""Prototype: fit a heterogeneous volume material by material (issue 22's interfaces item).

A material interface (a step in the data) costs a C2 cubic 1-voxel cells about three voxels
either side; inside one material the data are smooth. This script measures what fitting each
material on its own saves: it splits the active voxels into materials (connected regions
whose neighbouring voxels differ by less than --jump of the range in every channel of every
grid), writes each material as a .vdb of its own voxels, fits each with
`vdb2ts --voxel-mask on` (the model is the background outside the material, and the mask's
stand-ins extend the material's data over the rest of its leaves), and compares control
points, bytes and wall time with the one-model fit of the whole volume. It also estimates the
bytes of the label field a material model would store: per 8^3 leaf one label byte, and for
the leaves holding several materials a 512-bit mask per material but the last, compressed
with lzma (a stand-in for zstd).

Usage (needs /usr/bin/python3's pyopenvdb and numpy):
  /usr/bin/python3 scripts/bench/materials_proto.py out/bench/full/procedural128.vdb \
      --vdb2ts build/converters/vdb2ts [--tolerance 0.01] [--jump 0.1] [--work /tmp/materials]
"""
import argparse
import lzma
import os
import re
import subprocess
import sys
import time

import numpy as np
import pyopenvdb as vdb

ap = argparse.ArgumentParser()
ap.add_argument("vdb")
ap.add_argument("--vdb2ts", default="build/converters/vdb2ts")
ap.add_argument("--tolerance", type=float, default=0.01)
ap.add_argument("--jump", type=float, default=0.1, help="a step between neighbours, in fractions of the range")
ap.add_argument("--min-voxels", type=int, default=64, help="smaller regions join the one-model remainder")
ap.add_argument("--work", default="/tmp/materials")
args = ap.parse_args()
os.makedirs(args.work, exist_ok=True)

grids = [g for g in vdb.readAll(args.vdb)[0] if g.valueTypeName in ("float", "double", "vec3s")]
lo = np.array([min(g.evalActiveVoxelBoundingBox()[0][a] for g in grids) for a in range(3)])
hi = np.array([max(g.evalActiveVoxelBoundingBox()[1][a] for g in grids) for a in range(3)])
shape = tuple(int(x) for x in hi - lo + 1)
arrays, active = [], np.zeros(shape, bool)
for g in grids:
    nc = 3 if g.valueTypeName == "vec3s" else 1
    a = np.zeros(shape + ((3,) if nc == 3 else ()), np.float32)
    g.copyToArray(a, ijk=tuple(int(x) for x in lo))
    m = np.zeros(shape, bool)
    for it in g.citerOnValues():  # active voxels (tiles are not expected in these volumes)
        if it.count == 1:
            p = np.array(it.min) - lo
            m[p[0], p[1], p[2]] = True
    active |= m
    bg = np.array(g.background, np.float64).reshape(-1)
    chans = a.reshape(shape + (nc,)).astype(np.float64)
    vals = chans[m]
    rng = max(1e-30, float(max(np.max(vals.max(0) - bg.min()), np.max(bg.max() - vals.min(0)), np.max(vals.max(0) - vals.min(0)))))
    arrays.append((g, chans / rng))

# Connected regions along the edges without a step: min-label propagation with pointer jumping.
n = int(np.prod(shape))
label = np.arange(n, dtype=np.int64).reshape(shape)
label[~active] = n
t0 = time.time()
uncut = []
for ax in range(3):
    sl0 = [slice(None)] * 3
    sl1 = [slice(None)] * 3
    sl0[ax] = slice(0, -1)
    sl1[ax] = slice(1, None)
    ok = active[tuple(sl0)] & active[tuple(sl1)]
    for _, c in arrays:
        ok &= np.max(np.abs(c[tuple(sl0)] - c[tuple(sl1)]), axis=-1) < args.jump
    uncut.append((tuple(sl0), tuple(sl1), ok))
flat = label.reshape(-1)
while True:
    before = label.copy()
    for s0, s1, ok in uncut:
        a, b = label[s0], label[s1]
        m = np.minimum(a, b)
        label[s0] = np.where(ok, m, a)
        label[s1] = np.where(ok, m, label[s1])
    f = label.reshape(-1)
    act = f < n
    f[act] = f[f[act]]  # pointer jumping: a voxel's label is a voxel of its region
    if np.array_equal(before, label):
        break
ids, counts = np.unique(label[active], return_counts=True)
big = ids[counts >= args.min_voxels]
print(f"{len(ids)} regions ({len(big)} of at least {args.min_voxels} voxels) in {time.time() - t0:.1f} s")
regions = [(int(i), label == i) for i in big]
rest = active & ~np.isin(label, big)
if rest.any():
    regions.append((-1, rest))


def fit(path, out, extra):
    t = time.time()
    r = subprocess.run([args.vdb2ts, path, out, "--tolerance", str(args.tolerance)] + extra,
                       capture_output=True, text=True)
    wall = time.time() - t
    if r.returncode not in (0, 3):
        sys.exit(r.stderr)
    cps = sum(int(m.group(1)) for m in re.finditer(r"^\S+\s+\d+\s+(\d+)\s", r.stdout, re.M))
    errs = [float(m.group(1)) for m in re.finditer(r"^\S+\s+\d+\s+\d+\s+\S+\s+([0-9.]+)%", r.stdout, re.M)]
    return cps, os.path.getsize(out), wall, max(errs) if errs else float("nan")


whole = fit(args.vdb, os.path.join(args.work, "whole.ts"), [])
rows, total = [], [0, 0, 0.0, 0.0]
for k, (rid, m) in enumerate(regions):
    out = []
    for g, _ in arrays:
        ng = g.deepCopy()
        ng.clear()
        acc, src = ng.getAccessor(), g.getConstAccessor()
        for p in np.argwhere(m):
            ijk = tuple(int(x) for x in p + lo)
            acc.setValueOn(ijk, src.getValue(ijk))
        out.append(ng)
    path = os.path.join(args.work, f"material{k}.vdb")
    vdb.write(path, grids=out)
    r = fit(path, os.path.join(args.work, f"material{k}.ts"), ["--voxel-mask", "on"])
    rows.append((k, int(m.sum()), *r))
    for i in range(3):
        total[i] += r[i]
    total[3] = max(total[3], r[3])

# The label field: per leaf a byte, per mixed leaf a mask per material but the last.
lab = np.full(shape, 255, np.int64)
for k, (_, m) in enumerate(regions):
    lab[m] = k
o = lo - (lo // 8) * 8
padded = np.full(tuple(int(((s + oo + 7) // 8) * 8) for s, oo in zip(shape, o)), 255, np.int64)
padded[o[0]:o[0] + shape[0], o[1]:o[1] + shape[1], o[2]:o[2] + shape[2]] = lab
L = padded.reshape(padded.shape[0] // 8, 8, padded.shape[1] // 8, 8, padded.shape[2] // 8, 8)
L = L.transpose(0, 2, 4, 1, 3, 5).reshape(-1, 512)
head, masks, mixed = bytearray(), bytearray(), 0
for leaf in L:
    ms = sorted(set(np.unique(leaf[leaf != 255]).tolist()))
    if len(ms) <= 1:
        head.append(ms[0] if ms else 255)
        continue
    mixed += 1
    head.append(254)
    for mat in ms[:-1]:
        masks += np.packbits(leaf == mat).tobytes()
labels = len(lzma.compress(bytes(head) + bytes(masks), preset=9))

print(f"\n| model | voxels | control points | bytes | wall | max err |")
print(f"| --- | --- | --- | --- | --- | --- |")
print(f"| whole volume, one model | {int(active.sum()):,} | {whole[0]:,} | {whole[1]:,} | {whole[2]:.1f} s | {whole[3]:.3f}% |")
for k, nv, cps, size, wall, err in rows:
    print(f"| material {k} | {nv:,} | {cps:,} | {size:,} | {wall:.1f} s | {err:.3f}% |")
print(f"| label field ({mixed} mixed leaves of {len(L)}) | - | - | {labels:,} | - | - |")
print(f"| materials, total | {int(active.sum()):,} | {total[0]:,} | {total[1] + labels:,} | {total[2]:.1f} s | {total[3]:.3f}% |")
print(f"\nratios (materials / whole): control points {total[0] / whole[0]:.3f}, bytes {(total[1] + labels) / whole[1]:.3f}, "
      f"wall {total[2] / whole[2]:.3f}")
