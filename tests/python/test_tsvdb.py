# SPDX-License-Identifier: Apache-2.0
"""The Python module: fits from NumPy arrays and pyopenvdb grids meet their tolerance at every
voxel (checked here, voxel by voxel), sampling and gradients are vectorised and agree with
single points and finite differences, files round-trip, renders frame the volume, errors are
Python exceptions with the C++ message, results do not depend on the thread count, and the
README's Python example runs."""

import os
import re
import threading
import time

import numpy as np
import pytest

import tsvdb


def fog_sphere(n=40, radius=13.0, ramp=3.0):
    """A fog ball: 1 inside, 0 outside, a linear ramp of `ramp` voxels, with a smooth bump."""
    x, y, z = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    c = (n - 1) / 2.0
    r = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    d = np.clip((radius - r) / ramp, 0.0, 1.0) * (0.8 + 0.2 * np.sin(0.3 * x) * np.cos(0.2 * y))
    return d.astype(np.float32)


VOXEL = 0.5
ORIGIN = (-3.0, 1.0, 2.0)


def world_of(ijk):
    return np.asarray(ORIGIN) + VOXEL * np.asarray(ijk, dtype=np.float64)


@pytest.fixture(scope="module")
def sphere():
    return fog_sphere()


@pytest.fixture(scope="module")
def model(sphere):
    return tsvdb.fit(sphere, voxel_size=VOXEL, origin=ORIGIN, tolerance=0.01)


def test_fit_meets_the_tolerance_at_every_voxel(sphere, model):
    ijk = np.argwhere(np.ones(sphere.shape, bool))
    values = model.sample(world_of(ijk))
    err = np.abs(values - sphere[tuple(ijk.T)].astype(np.float64)).max()
    value_range = max(sphere.max(), 0.0) - min(sphere.min(), 0.0)
    assert err <= 0.01 * value_range
    info = model.info()
    assert info["attributes"][0]["name"] == "density"
    assert info["attributes"][0]["fit"]["tolerance_reached"]
    assert info["attributes"][0]["coding"] == "quantised"
    assert info["file"] is None
    assert info["voxel_size"] == [VOXEL, VOXEL, VOXEL]


def test_index_and_world_points_agree(sphere, model):
    rng = np.random.default_rng(3)
    ijk = rng.uniform(-2, sphere.shape[0] + 2, size=(500, 3))
    assert np.array_equal(model.sample(ijk, world=False), model.sample(world_of(ijk)))


def test_batches_match_single_points_and_gradients_finite_differences(model):
    rng = np.random.default_rng(1)
    p = world_of(rng.uniform(0, 40, size=(3000, 3)))
    v = model.sample(p)
    assert v.shape == (3000,) and v.dtype == np.float64
    for i in range(0, 3000, 300):
        assert model.sample(p[i])[0] == v[i]
    g = model.gradient(p)
    assert g.shape == (3000, 3)
    h = 1e-2  # world units; the float coefficients' rounding stays far below the tolerance
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (model.sample(p + e) - model.sample(p - e)) / (2 * h)
        inside = model.sample(p + e, masked=False) == model.sample(p + e)  # both ends active
        inside &= model.sample(p - e, masked=False) == model.sample(p - e)
        assert inside.sum() > 1000
        assert np.abs(g[inside, a] - fd[inside]).max() < 2e-3


def test_write_read_round_trip(model, tmp_path):
    p = world_of(np.random.default_rng(2).uniform(0, 40, size=(1000, 3)))
    path = tmp_path / "m.ts"
    tsvdb.write(model, path)
    back = tsvdb.read(path)
    assert back.attributes == ["density"]
    assert np.array_equal(back.sample(p), model.sample(p))
    info = back.info()
    assert info["file_bytes"] == os.path.getsize(path)
    assert info["format_version"] == 3
    assert sum(s["bytes"] for s in info["sections"]) == info["file_bytes"] - 12  # magic + version


def test_evaluation_only_read_samples_the_bricks(model, tmp_path):
    # The quickest read: bricks, no lattice. Values within the bricks' 16-bit rounding of the
    # full read's, gradients too, single points equal to batches; the lattice's counts are
    # null in info() and write refuses with a message naming the option.
    path = tmp_path / "m.ts"
    tsvdb.write(model, path)
    full, ev = tsvdb.read(path), tsvdb.read(path, evaluation_only=True)
    p = world_of(np.random.default_rng(5).uniform(-2, 42, size=(4000, 3)))
    v, vf = ev.sample(p), full.sample(p)
    assert 0 < np.abs(v - vf).max() < 1e-4
    for i in range(0, 4000, 400):
        assert ev.sample(p[i])[0] == v[i]
    assert np.abs(ev.gradient(p) - full.gradient(p)).max() < 1e-2
    a = ev.info()["attributes"][0]
    assert a["evaluation_only"] and a["control_points"] is None and a["cells"] is None
    assert full.info()["attributes"][0]["evaluation_only"] is False
    with pytest.raises(ValueError, match="evaluation_only"):
        ev.write(tmp_path / "again.ts")
    assert not (tmp_path / "again.ts").exists()


def test_thread_count_does_not_change_results(sphere):
    p = world_of(np.random.default_rng(4).uniform(0, 40, size=(20000, 3)))
    m1 = tsvdb.fit(sphere, voxel_size=VOXEL, origin=ORIGIN, threads=1)
    m2 = tsvdb.fit(sphere, voxel_size=VOXEL, origin=ORIGIN, threads=2)
    assert np.array_equal(m1.sample(p, threads=1), m2.sample(p, threads=2))
    assert np.array_equal(m1.gradient(p, threads=1), m1.gradient(p, threads=2))


def test_colour_attribute():
    d = fog_sphere(24, radius=8.0)
    rgb = np.stack([d, 0.5 * d, np.full_like(d, 0.25) * (d > 0)], axis=-1)
    m = tsvdb.fit(rgb, name="Cd")
    ijk = np.argwhere(np.ones(d.shape, bool)).astype(np.float64)
    v = m.sample(ijk, world=False)
    assert v.shape == (ijk.shape[0], 3)
    assert np.abs(v - rgb.reshape(-1, 3)).max() <= 0.01 * 1.0
    with pytest.raises(ValueError, match="3 channels"):
        m.gradient(ijk)


def test_pyopenvdb_grid_gives_the_model_of_its_array(sphere):
    vdb = pytest.importorskip("pyopenvdb")
    g = vdb.FloatGrid()
    g.copyFromArray(sphere)
    g.transform = vdb.createLinearTransform(voxelSize=VOXEL)
    g.name = "density"
    m = tsvdb.fit(g)
    ref = tsvdb.fit(sphere, voxel_size=VOXEL)
    p = VOXEL * np.random.default_rng(5).uniform(0, 40, size=(5000, 3))
    assert np.array_equal(m.sample(p), ref.sample(p))
    assert m.info()["metadata"]["grid.density.value_type"] == "float"


def test_render_frames_the_volume(model):
    img = tsvdb.render(model, width=80, height=60)
    assert img.shape == (60, 80, 4) and img.dtype == np.float32
    assert img[30, 40, 3] > 0.5
    assert not img[0, :, 3].any() and not img[-1, :, 3].any()
    assert not img[:, 0, 3].any() and not img[:, -1, 3].any()
    assert (img[:, 40, 3] > 0).sum() > 20


def test_errors_are_python_exceptions(model, tmp_path):
    with pytest.raises(KeyError, match="nope"):
        model.sample(np.zeros((1, 3)), attribute="nope")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        model.sample(np.zeros((4, 2)))
    with pytest.raises(OSError, match="missing.ts"):
        tsvdb.read(tmp_path / "missing.ts")
    bad = tmp_path / "bad.ts"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.ts"):
        tsvdb.read(bad)
    with pytest.raises(ValueError, match="3-D"):
        tsvdb.fit(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="only the background"):
        tsvdb.fit(np.zeros((8, 8, 8), np.float32))
    with pytest.raises(ValueError, match="tolerance"):
        tsvdb.fit(fog_sphere(16, 5.0), tolerance=2.0)
    with pytest.raises(ValueError, match="shading"):
        tsvdb.render(model, width=8, height=8, shading="toon")


def test_nonfinite_voxels_are_refused_or_skipped():
    d = fog_sphere(16, 5.0)
    d[7, 8, 9] = np.nan
    with pytest.raises(ValueError, match=r"1 NaN/Inf voxels \(first at \[7,8,9\]\)"):
        tsvdb.fit(d)
    m = tsvdb.fit(d, skip_nonfinite=True)
    assert m.info()["attributes"][0]["fit"]["samples"] == d.size - 1


def test_progress_and_the_gil(sphere):
    rounds = []
    ticks = [0]
    done = threading.Event()

    def tick():
        while not done.is_set():
            ticks[0] += 1
            time.sleep(0.001)

    t = threading.Thread(target=tick)
    t.start()
    try:
        tsvdb.fit(sphere, tolerance=0.005, progress=lambda name, s: rounds.append((name, s["max_error"])))
    finally:
        done.set()
        t.join()
    assert rounds and rounds[0][0] == "density"
    # The fit ran with the GIL released: the other Python thread kept running.
    assert ticks[0] > 50


def test_readme_python_example(tmp_path):
    readme = os.environ.get("TSVDB_README", os.path.join(os.path.dirname(__file__), "..", "..", "README.md"))
    with open(readme) as f:
        text = f.read()
    m = re.search(r"<!-- example: python -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md has no Python example block"
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        exec(compile(m.group(1), "README.md", "exec"), {})
    finally:
        os.chdir(cwd)


def test_surface_render(model):
    img = tsvdb.render(model, width=64, height=48, shading="surface", isovalue=0.5)
    assert img[24, 32, 3] == 1.0 and 0.0 < img[24, 32, 0] <= 1.0
    assert not img[0, 0].any()


def test_voxel_mask_choices():
    # A smooth field cut by a box that is not leaf-aligned: "auto" keeps the active voxels as
    # the model's voxel mask (as vdb2ts --voxel-mask does), so the model is the background
    # outside the box and fits no step at its faces; "off" fits those voxels as samples.
    a = np.zeros((32, 32, 32), np.float32)
    x, y, z = np.mgrid[3:27, 2:29, 5:22].astype(np.float64)
    a[3:27, 2:29, 5:22] = 0.6 + 0.2 * np.sin(0.2 * x + 0.1 * y) * np.cos(0.15 * z)
    auto = tsvdb.fit(a, tolerance=0.01, threads=1)
    off = tsvdb.fit(a, tolerance=0.01, threads=1, voxel_mask="off")
    assert auto.info()["partial_blocks"] > 0
    assert off.info()["partial_blocks"] == 0
    cps = lambda m: m.info()["attributes"][0]["control_points"]
    assert 3 * cps(auto) < 2 * cps(off), (cps(auto), cps(off))
    inside = np.argwhere(a > 0)
    outside = np.argwhere(a == 0)
    assert np.abs(auto.sample(inside, world=False) - a[tuple(inside.T)]).max() <= 0.01 * 0.8
    assert np.all(auto.sample(outside, world=False) == 0.0)
    with pytest.raises(ValueError, match="voxel_mask"):
        tsvdb.fit(a, voxel_mask="sometimes")


def test_materials_choices():
    # Two smooth materials meeting in a step (a jump of half the range at x = 12): "auto" fits
    # each on its own (vdb2ts --materials), with fewer control points than one spline, which
    # needs fine cells along the step; both within the tolerance at every voxel.
    a = np.zeros((24, 24, 24), np.float32)
    x, y, z = np.mgrid[0:24, 0:24, 0:24].astype(np.float64)
    a[...] = 0.2 + 0.05 * np.sin(0.3 * y) * np.cos(0.2 * z) + 0.002 * x
    a[12:] += 0.5
    split = tsvdb.fit(a, tolerance=0.01, threads=1)
    one = tsvdb.fit(a, tolerance=0.01, threads=1, materials="off")
    assert split.info()["materials"] == 2 and one.info()["materials"] == 0
    cps = lambda m: m.info()["attributes"][0]["control_points"]
    assert cps(split) < cps(one), (cps(split), cps(one))
    ijk = np.argwhere(np.ones_like(a, bool))
    rng = float(a.max())  # the background, 0, is the least value
    for m in (split, one):
        assert np.abs(m.sample(ijk, world=False) - a[tuple(ijk.T)]).max() <= 0.01 * rng
    with pytest.raises(ValueError, match="materials"):
        tsvdb.fit(a, materials="sometimes")
