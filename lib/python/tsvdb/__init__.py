# SPDX-License-Identifier: Apache-2.0
"""tsvdb: compact, continuous T-spline models of volumes, from NumPy or OpenVDB.

    import numpy as np, tsvdb
    model = tsvdb.fit(density, voxel_size=0.5, tolerance=0.01)   # (X, Y, Z) array
    values = model.sample(points)                                 # (N, 3) world points
    tsvdb.write(model, "density.ts")
    rgba = tsvdb.render(model, width=640, height=480)             # (H, W, 4) float32

The models are those of the command-line tools (vdb2ts writes them, tsrender renders them,
ts2vdb bakes them back into grids); the work runs in C++ with the GIL released.
"""

import json as _json
import os as _os
import tempfile as _tempfile

import numpy as _np

from . import _core

__version__ = _core.__version__
__all__ = ["Model", "fit", "read", "write", "render"]


class Model:
    """A fitted T-spline model: one or more named attributes over a common domain.

    Get one from fit() or read(). Attributes are scalars (density, opacity, ...) or colours
    (3 channels); points are world coordinates unless world=False (index, i.e. voxel, units).
    """

    def __init__(self, core):
        self._core = core

    @property
    def attributes(self):
        """The attribute names, in file order."""
        return list(self._core.attributes)

    def _attribute(self, attribute):
        return self.attributes[0] if attribute is None else attribute

    def sample(self, points, attribute=None, world=True, masked=True, threads=0):
        """Values at points.

        points: array-like of shape (N, 3). attribute: its name (default: the first).
        world: points in world coordinates (False: index/voxel coordinates).
        masked: outside the source's active blocks the value is the background, as in the
        source volume (False: the model's value wherever it is defined).
        threads: worker threads (0: every core).
        Returns an (N,) float64 array, or (N, 3) for a colour attribute.
        """
        return self._core.sample(_points(points), self._attribute(attribute), world, masked, threads)

    def gradient(self, points, attribute=None, world=True, masked=True, threads=0):
        """Exact gradients of a scalar attribute at points: an (N, 3) float64 array, per unit
        of the points' coordinates (world units unless world=False). Zero outside the
        model's active region."""
        return self._core.gradient(_points(points), self._attribute(attribute), world, masked, threads)

    def info(self):
        """What `tsinfo --json` prints, as a dict: domain, transform, attributes (control
        points, coding, fit statistics), metadata; the file fields are None for a model that
        was not read from a file."""
        return _json.loads(self._core.info_json())

    def write(self, path):
        """Write the model to a .ts file (atomically: a temporary file renamed into place)."""
        self._core.write(_os.fspath(path))

    def __repr__(self):
        return "<tsvdb.Model attributes=%r>" % (self.attributes,)


def _points(points):
    p = _np.ascontiguousarray(points, dtype=_np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p.reshape(1, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError("points must have shape (N, 3), got %s" % (p.shape,))
    return p


def _settings(tolerance, lossless, smoothing, max_iterations, min_cell, skip_nonfinite, threads, progress,
              voxel_mask="auto", materials="auto"):
    s = _core.FitSettings()
    s.tolerance = float(tolerance)
    s.lossless = bool(lossless)
    s.smoothing = -1.0 if smoothing is None else float(smoothing)
    s.max_iterations = 0 if max_iterations is None else int(max_iterations)
    s.min_cell = 0 if min_cell is None else int(min_cell)
    s.skip_nonfinite = bool(skip_nonfinite)
    s.threads = int(threads)
    s.voxel_mask = str(voxel_mask)
    s.materials = str(materials)
    s.progress = progress
    return s


def _is_openvdb_grid(obj):
    return type(obj).__module__.split(".")[0] in ("pyopenvdb", "openvdb") and hasattr(obj, "activeVoxelCount")


def fit(data, voxel_size=1.0, origin=(0.0, 0.0, 0.0), name="density", background=0.0, active_tolerance=0.0,
        tolerance=0.01, lossless=False, smoothing=None, max_iterations=None, min_cell=None, skip_nonfinite=False,
        threads=0, progress=None, voxel_mask="auto", materials="auto"):
    """Fit a volume with an adaptive T-spline model, as vdb2ts does.

    data: a NumPy array (X, Y, Z) of float32/float64 values, or (X, Y, Z, 3) for a colour,
    indexed data[i, j, k] at voxel (i, j, k); or a pyopenvdb grid, or a list of grids sharing a
    transform (one attribute each, named after the grids).

    For an array: voxel_size (a number or 3) and origin (the world position of voxel
    (0, 0, 0)) give the transform; name the attribute; background is the value outside the
    data. Voxels within active_tolerance of the background are inactive, as
    pyopenvdb's copyFromArray makes them, and the model is the background where the source
    has no active data.

    tolerance: the max error allowed at every sample, as a fraction of the value range.
    lossless: store the control values as solved (default: quantised and entropy-coded,
    within the same tolerance). smoothing, max_iterations, min_cell: vdb2ts's --smoothing,
    --max-iterations, --min-cell (None: its defaults). skip_nonfinite: NaN/Inf voxels are not
    samples (default: an error). threads: 0 for every core. progress: called as
    progress(attribute_name, stats_dict) after each refinement round (in a model of
    materials the name holds the part too: "Cd (material 2/4)"). voxel_mask: vdb2ts's
    --voxel-mask: "on" keeps the active voxels as a mask (the model is the background
    elsewhere, as the source is) and fits them only, "off" fits the inactive voxels of active
    8^3 blocks as samples at the background, "auto" (default) keeps the mask where the active
    region ends in a step (a crop, a hard mask). materials: vdb2ts's --materials: "on" splits
    the volume into materials (connected regions without a step of a tenth of the range
    between neighbours) and fits each on its own, so that the steps between them cost no
    control points; "off" fits one spline per attribute; "auto" (default) splits where such
    regions hold nearly every voxel and meet along most of the steps (an object of distinct
    materials, not a fog ramp or an MRI).

    Ctrl-C stops the fit (KeyboardInterrupt). Returns a Model.
    """
    s = _settings(tolerance, lossless, smoothing, max_iterations, min_cell, skip_nonfinite, threads, progress,
                  voxel_mask, materials)
    grids = data if isinstance(data, (list, tuple)) else [data]
    if grids and all(_is_openvdb_grid(g) for g in grids):
        # The grids travel through a .vdb file: their sparse topology, transform and metadata
        # arrive exactly as OpenVDB stores them.
        import pyopenvdb
        names = [g.name or "grid%d" % i for i, g in enumerate(grids)]
        for g, n in zip(grids, names):
            if not g.name:
                g.name = n
        with _tempfile.TemporaryDirectory(prefix="tsvdb-") as d:
            path = _os.path.join(d, "grids.vdb")
            pyopenvdb.write(path, grids=list(grids))
            return Model(_core.fit_file(path, names, s))
    a = _np.asarray(data)
    if a.dtype not in (_np.float32, _np.float64):
        if not _np.issubdtype(a.dtype, _np.number):
            raise TypeError("data must be a numeric array or pyopenvdb grid(s), got %s" % (type(data).__name__,))
        a = a.astype(_np.float32)
    if a.ndim == 4:
        a = a.astype(_np.float32, copy=False)
    a = _np.ascontiguousarray(a)
    vs = [float(voxel_size)] if _np.isscalar(voxel_size) else [float(v) for v in voxel_size]
    bg = [float(background)] if _np.isscalar(background) else [float(v) for v in background]
    return Model(_core.fit_array(a, vs, [float(v) for v in origin], str(name), bg, float(active_tolerance), s))


def read(path, lazy=False, evaluation_only=False):
    """Read a .ts model (written by vdb2ts, tsvdb.write or Model.write).

    lazy: expand each cell into its Bezier elements on the first evaluation inside it, instead
    of every cell at load. Loading is then quicker and takes less memory, which suits a model
    that is only partly sampled (a render, a few probes); sampling is slower, because every
    lookup checks whether its cell has been expanded yet.

    evaluation_only: keep only what evaluation needs, as tsrender does: each attribute becomes
    one uniform B-spline per 8^3-voxel block (its brick, summed on the first evaluation in the
    block), and the lattice is dropped. Loading is the quickest and takes the least memory;
    sample, gradient and render work, with values within the rounding of the bricks' 16-bit
    coefficients (about 1e-5 of the attribute's range) of a full read's. write does not (read
    the file again without it), and info() gives null for the lattice's counts.
    """
    return Model(_core.read(_os.fspath(path), bool(lazy), bool(evaluation_only)))


def write(model, path):
    """Write a model to a .ts file."""
    model.write(path)


def render(model, width=640, height=480, shading="auto", attribute=None, color=None, frame=True, translate=None,
           rotate=None, lookat=None, fov=None, step=1.0, sampling="uniform", background=(0.0, 0.0, 0.0, 0.0),
           threads=0, isovalue=None):
    """Ray-cast a model, as tsrender does; returns an (height, width, 4) float32 array of
    premultiplied linear RGBA, top row first.

    shading: "auto" (emission for a colour + opacity model, else vdb_render's scattering
    look), "emission", "scatter", or "surface": the isosurface at `isovalue` (default: the
    middle of the attribute's value range) lit with the model's exact normals. attribute / color: the scalar and colour attributes
    (default: picked by name). frame: back the camera off along its view direction until
    the active region fills the view (False: the camera stays at translate, vdb_render's
    default being the world origin). translate, rotate (degrees) and lookat are vdb_render's
    camera; fov in degrees. step: the primary step in voxels; sampling: "uniform" or
    "adaptive". background: premultiplied RGBA behind the volume. Ctrl-C stops the render.
    """
    return _core.render(model._core, int(width), int(height), shading, attribute, color, bool(frame),
                        None if translate is None else [float(v) for v in translate],
                        None if rotate is None else [float(v) for v in rotate],
                        None if lookat is None else [float(v) for v in lookat],
                        -1.0 if fov is None else float(fov), float(step), sampling,
                        [float(v) for v in background], int(threads),
                        None if isovalue is None else float(isovalue))
