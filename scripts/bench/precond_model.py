#!/usr/bin/env python3
# SPDX-License-Identifier: Apache-2.0
"""Preconditioners for the fit's normal equations on a model problem.

The model problem is the fit on a lattice of 1-voxel cells everywhere (what vdb2ts builds
where the data have detail): uniform cubic B-splines with knots on the voxel grid, one sample
per voxel of every 8^3 block that holds an active voxel (inactive ones at the background, as
vdb2ts samples them), and the thin-plate term with sigma per voxel. The operator is applied
matrix-free by separable convolutions. It compares preconditioned CG with
  - kron: the exact inverse of the data term's Kronecker product of 1-D Gram matrices
    ([1, 8, 18, 8, 1] / 36 per axis: banded solves along x, y and z), and
  - jacobi: the diagonal (with --jacobi),
and prints the iterations to reach each relative residual. Usage (needs numpy, scipy and
/usr/bin/python3's pyopenvdb):
  build/bench-venv/bin/pip install scipy==1.11.4 numpy==1.24.2
  build/bench-venv/bin/python scripts/bench/precond_model.py out/bench/full/mri128.vdb [--sigma 1e-5] [--jacobi]
"""
import argparse
import sys
import time

import numpy as np
import pyopenvdb as vdb
from scipy.linalg import solve_banded
from scipy.ndimage import convolve1d

ap = argparse.ArgumentParser()
ap.add_argument("vdb")
ap.add_argument("--sigma", type=float, default=1e-5)
ap.add_argument("--jacobi", action="store_true")
args = ap.parse_args()

g = vdb.read(args.vdb, vdb.readAllGridMetadata(args.vdb)[0]["name"])
bb = g.evalActiveVoxelBoundingBox()
lo = np.array(bb[0])
dim = tuple(np.array(bb[1]) - lo + 1)
val = np.zeros(dim, np.float32)
g.copyToArray(val, ijk=bb[0])
act = np.zeros(dim, bool)
for it in g.iterOnValues():
    a = np.array(it["min"]) - lo
    b = np.array(it["max"]) - lo + 1
    act[a[0]:b[0], a[1]:b[1], a[2]:b[2]] = True
blk = np.zeros(dim, bool)
for i in range(0, dim[0], 8):
    for j in range(0, dim[1], 8):
        for k in range(0, dim[2], 8):
            if act[i:i + 8, j:j + 8, k:k + 8].any():
                blk[i:i + 8, j:j + 8, k:k + 8] = True
Q = np.where(blk, val, 0).astype(np.float64)
W = blk.astype(np.float64)

b = np.array([1, 4, 1]) / 6.0  # a cubic B-spline at its knots


def Aop(c):  # control values (anchors -1..n per axis) -> values at the samples
    y = c
    for ax in range(3):
        y = convolve1d(y, b, axis=ax, mode="constant")
    return y[1:-1, 1:-1, 1:-1]


def ATop(r):
    y = np.pad(r, 1)
    for ax in range(3):
        y = convolve1d(y, b, axis=ax, mode="constant")
    return y


def B(x, d):  # uniform cubic B-spline centred at 0 and its derivatives
    x = np.asarray(x, float)
    a = np.abs(x)
    s = np.sign(x)
    if d == 0:
        return np.where(a < 1, 2 / 3 - a**2 + a**3 / 2, np.where(a < 2, (2 - a)**3 / 6, 0))
    if d == 1:
        return s * np.where(a < 1, -2 * a + 1.5 * a**2, np.where(a < 2, -(2 - a)**2 / 2, 0))
    return np.where(a < 1, -2 + 3 * a, np.where(a < 2, 2 - a, 0))


gx, gw = np.polynomial.legendre.leggauss(4)


def moment(d, off):  # integral of B^(d)(x) B^(d)(x - off), 4-point Gauss per knot interval
    return sum(np.sum(0.5 * gw * B(a + 0.5 + 0.5 * gx, d) * B(a + 0.5 + 0.5 * gx - off, d)) for a in range(-2, 2))


m = [np.array([moment(d, o) for o in range(-3, 4)]) for d in range(3)]
terms = [(2, 0, 0, 1), (0, 2, 0, 1), (0, 0, 2, 1), (1, 1, 0, 2), (1, 0, 1, 2), (0, 1, 1, 2)]


def Sop(c):  # thin-plate term
    out = 0
    for dx, dy, dz, w in terms:
        y = c
        for ax, d in enumerate((dx, dy, dz)):
            y = convolve1d(y, m[d], axis=ax, mode="constant")
        out = out + w * y
    return out


supp = np.pad(W, 1)
for ax in range(3):
    supp = convolve1d(supp, np.ones(3), axis=ax, mode="constant")
U = supp > 0  # unknowns: anchors whose support meets a sample (the others are held)
print(f"{args.vdb}: {dim}, {int(act.sum())} active voxels, {int(blk.sum())} samples, {int(U.sum())} unknowns",
      flush=True)


def N(c):
    return (ATop(W * Aop(c)) + args.sigma * Sop(c)) * U


rhs = ATop(W * Q) * U
t = np.pad(W, 1)
for ax in range(3):
    t = convolve1d(t, b**2, axis=ax, mode="constant")
diag = np.where(U, t + args.sigma * (3 * m[2][3] * m[0][3]**2 + 6 * m[1][3]**2 * m[0][3]), 1)


def gram_banded(n):  # [1, 8, 18, 8, 1] / 36; the end anchors see one sample less
    ab = np.zeros((5, n))
    ab[0, 2:] = 1 / 36
    ab[1, 1:] = 8 / 36
    ab[2, :] = 18 / 36
    ab[3, :-1] = 8 / 36
    ab[4, :-2] = 1 / 36
    ab[2, 0] = ab[2, -1] = 17 / 36
    return ab


def kron_inv(r):
    y = r
    for ax in range(3):
        n = y.shape[ax]
        moved = np.moveaxis(y, ax, 0)
        y = np.moveaxis(solve_banded((2, 2), gram_banded(n), moved.reshape(n, -1)).reshape(moved.shape), 0, ax)
    return y


def pcg(M, tols=(1e-3, 1e-4, 1e-5, 1e-6), maxit=600):
    x = np.zeros_like(rhs)
    r = rhs - N(x)
    z = M(r) * U
    p = z.copy()
    rz = (r * z).sum()
    nb = np.linalg.norm(rhs)
    hits = {}
    for k in range(1, maxit + 1):
        Ap = N(p)
        al = rz / (p * Ap).sum()
        x += al * p
        r -= al * Ap
        rel = np.linalg.norm(r) / nb
        for tol in tols:
            if rel < tol and tol not in hits:
                hits[tol] = k
        if rel < tols[-1]:
            break
        z = M(r) * U
        rz2 = (r * z).sum()
        p = z + (rz2 / rz) * p
        rz = rz2
    return hits


for name, M in [("kron", kron_inv)] + ([("jacobi", lambda r: r / diag)] if args.jacobi else []):
    t0 = time.time()
    hits = pcg(M)
    print(f"{name}: iterations to relative residual " + ", ".join(f"{t:g}: {k}" for t, k in hits.items()) +
          f" ({time.time() - t0:.1f} s)", flush=True)
