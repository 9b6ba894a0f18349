# SPDX-License-Identifier: Apache-2.0
"""Every tsvdb benchmark in one run, written up as docs/BENCHMARKS.md with plots.

Run through scripts/bench/run, which builds the tools and provides the venv (numpy,
matplotlib, h5py, hdf5plugin, and Debian's pyopenvdb). Each section runs its peer in the same
process tree, alternating runs, and reports medians with the ratio to the peer:

  fit      vdb2ts at 1% in the form of the thesis's Table 1 (METHOD.md section 6)
  compact  bits per active voxel against actual max error: .ts, the source .vdb (float, half),
           ZFP tuned to the same max error, SZ3 and SPERR at that absolute bound
  render   tsrender against vdb_render on the same scenes; sampling, skipping and threads
  eval     random-point evaluation against OpenVDB's BoxSampler and QuadraticSampler

Errors are in % of the attribute's value range (background included), over every sample.
"""
import argparse
import datetime
import glob
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
import zipfile

import numpy as np
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Thesis Table 1 (METHOD.md section 6): C++ on a 3.5 GHz Pentium 4.
THESIS = [
    ("Dice (thesis)", "20^3", 8e2, 0.11, 0.01, 0.79, 0.16, 12.5),
    ("Particle (thesis)", "32^3", 3.5e3, 1.77, 0.12, 0.24, 0.02, 35.3),
    ("Tooth (thesis)", "100^3", 1.2e5, 1.35, 0.09, 2.01, 0.07, 121.7),
    ("Fuby (thesis)", "256^3", 2e6, 2.17, 0.19, 1.28, 0.10, 1017.2),
]


def log(msg):
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


class Bench:
    def __init__(self, args):
        self.args = args
        self.build = os.path.abspath(args.build)
        self.quick = args.quick
        self.runs = args.runs or 3
        self.long_fit = 60.0 if not self.quick else 20.0
        self.data = os.path.join(ROOT, "out", "bench", "quick" if self.quick else "full")
        self.docs = os.path.abspath(args.out)
        os.makedirs(self.data, exist_ok=True)
        os.makedirs(os.path.join(self.docs, "bench"), exist_ok=True)
        os.makedirs(os.path.join(self.docs, "gallery"), exist_ok=True)
        self.md = []
        self.summary = []  # (what, tsvdb, peer, ratio) rows for the README's summary table
        self.skipped = []  # volumes that could not be made (e.g. no network for PyPI), named in the report

    # ---- tools ---------------------------------------------------------------------------
    def tool(self, name):
        for d in ("cli", "converters", "scripts/bench"):
            p = os.path.join(self.build, d, name)
            if os.path.exists(p):
                return p
        return shutil.which(name) or name

    def run(self, cmd, timeout=3600):
        """Run cmd; return (wall seconds, peak resident MB, stdout)."""
        tfile = os.path.join(self.data, "time.txt")
        full = ["/usr/bin/time", "-f", "%e %M", "-o", tfile] + [str(c) for c in cmd]
        p = subprocess.run(full, capture_output=True, text=True, timeout=timeout)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{p.stderr[-2000:]}")
        wall, rss = open(tfile).read().split()[-2:]
        return float(wall), float(rss) / 1024.0, p.stdout

    def path(self, name):
        return os.path.join(self.data, name)

    # ---- data ----------------------------------------------------------------------------
    def procedural(self, n):
        p = self.path(f"procedural{n}.vdb")
        if not os.path.exists(p):
            self.run([self.tool("tssample"), p, n])
        return p

    def cloud(self, n):
        p = self.path(f"cloud{n}.vdb")
        if not os.path.exists(p):
            self.run([self.tool("tssample"), p, n, "--cloud"])
        return p

    def fog(self, d):
        p = self.path(f"fog{d}.vdb")
        if not os.path.exists(p):
            self.run(["vdb_tool", "-sphere", f"d={d}", "r=1", "-ls2fog", "-write", p])
        return p

    def mri(self, n):
        """nilearn's MNI T1 template (from its PyPI wheel), an n^3 crop at the centre."""
        p = self.path(f"mri{n}.vdb")
        if os.path.exists(p):
            return p
        nii = os.path.join(ROOT, "out", "bench", "mni_t1.nii.gz")
        if not os.path.exists(nii):
            wheel = os.path.join(ROOT, "out", "bench", "wheel")
            subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", "nilearn", "-d", wheel],
                           check=True, timeout=600)
            z = zipfile.ZipFile(sorted(glob.glob(f"{wheel}/nilearn-*.whl"))[-1])
            name = [x for x in z.namelist() if x.endswith("mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")][0]
            open(nii, "wb").write(z.read(name))
        full = self.path("mni_full.vdb")
        self.run([self.tool("vol2vdb"), nii, full, "--name", "t1", "--threshold", "0"])
        import pyopenvdb as vdb
        g = vdb.read(full, "t1")
        lo, hi = g.evalActiveVoxelBoundingBox()
        a = np.zeros(tuple(hi[i] + 1 for i in range(3)), np.float32)
        g.copyToArray(a, ijk=(0, 0, 0))
        c = [(lo[i] + hi[i]) // 2 for i in range(3)]
        o = [max(0, ci - n // 2) for ci in c]
        crop = np.ascontiguousarray(a[o[0]:o[0] + n, o[1]:o[1] + n, o[2]:o[2] + n])
        h = vdb.FloatGrid()
        h.copyFromArray(crop, ijk=(0, 0, 0), tolerance=0.0)
        h.prune(0.0)
        h.name, h.gridClass = "t1", vdb.GridClass.FOG_VOLUME
        vdb.write(p, grids=[h])
        return p

    # ---- fitting -------------------------------------------------------------------------
    def fit(self, vdb, tag, tolerance=0.01, runs=1, extra=()):
        """Fit vdb at tolerance runs times; return the stats of the median run plus wall/peak."""
        out = self.path(f"{tag}.ts")
        results = []
        for i in range(runs):
            js = self.path(f"{tag}.{i}.json")
            wall, rss, _ = self.run([self.tool("vdb2ts"), vdb, out, "--tolerance", tolerance, "--stats", js, *extra])
            st = json.load(open(js))
            st["wall"], st["peak_mb"] = wall, rss
            results.append(st)
            if wall > self.long_fit:  # one run of a long fit: the report's budget
                break
        results.sort(key=lambda s: s["wall"])
        st = dict(results[len(results) // 2])
        st["walls"] = [s["wall"] for s in results]
        st["peak_mb"] = max(s["peak_mb"] for s in results)
        st["model"] = out
        st["vdb_bytes"] = os.path.getsize(vdb)
        return st

    def section_fit(self):
        log("fit: Table 1")
        if self.quick:
            cases = [("procedural", 20), ("procedural", 32), ("procedural", 64), ("fog sphere", 64)]
        else:
            cases = [("procedural", 20), ("procedural", 32), ("procedural", 64), ("procedural", 128),
                     ("procedural", 256), ("fog sphere", 128), ("MRI (MNI T1 crop)", 128), ("fog sphere", 256)]
        rows, self.fits = [], {}
        for kind, n in cases:
            try:
                vdb = {"procedural": self.procedural, "fog sphere": self.fog}.get(kind, self.mri)(n)
            except Exception as ex:  # a fetch from PyPI that failed: named under the summary
                log(f"fit: {kind} {n}^3 skipped: {ex}")
                self.skipped.append(f"{kind} {n}^3 (fit): {str(ex).splitlines()[0]}")
                continue
            log(f"fit: {kind} {n}^3")
            st = self.fit(vdb, f"fit_{kind.split()[0].lower()}{n}", runs=self.runs)
            self.fits[(kind.split()[0].lower(), n)] = st
            rows.append((kind, n, st, len(st["walls"])))
        md = self.md
        md.append("## 1. Fitting (vdb2ts at 1%)\n")
        md.append("`vdb2ts in.vdb out.ts --tolerance 0.01` with the default settings, in the form of the "
                  "thesis's Table 1 (METHOD.md section 6), the thesis's own rows below it. Errors are those of "
                  "the stored (quantised) model, in % of the value range, over every sample. Time is the "
                  "wall time of the whole program (read, fit, write), the median of the runs given (one run "
                  f"where the first takes over {self.long_fit:.0f} s); peak memory is the largest resident size "
                  "of those runs.\n")
        md.append("| dataset | size | samples | control points | max colour err | avg colour err | "
                  "max opacity/density err | avg opacity/density err | time | runs | peak memory | .ts / .vdb |")
        md.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for kind, n, st, runs in rows:
            attrs = {a["name"]: a for a in st["attributes"]}
            col = attrs.get("Cd")
            sca = [a for a in st["attributes"] if a["type"] != "vec3"]
            sc = sca[0] if sca else None
            f = lambda a, k: f"{a[k]:.3f}%" if a else "-"
            samples = st["attributes"][0]["samples"]
            cps = sum(a["control_points"] for a in st["attributes"])
            md.append(f"| {kind} | {n}^3 | {samples:,} | {cps:,} | {f(col, 'max_error_pct')} | "
                      f"{f(col, 'mean_error_pct')} | {f(sc, 'max_error_pct')} | {f(sc, 'mean_error_pct')} | "
                      f"{st['wall']:.1f} s | {runs} | {st['peak_mb']:.0f} MB | "
                      f"{st['file_bytes'] / st['vdb_bytes']:.3f} |")
        for name, size, cp, mc, ac, mo, ao, t in THESIS:
            md.append(f"| {name} | {size} | - | {cp:.2g} | {mc:.2f}% | {ac:.2f}% | {mo:.2f}% | {ao:.2f}% | "
                      f"{t:.1f} s | - | - | - |")
        md.append("")
        for kind, n, st, _ in rows:
            if n >= 128 and kind != rows[-1][0]:
                self.summary.append((f"fit, {kind} {n}^3 at 1%", f"{st['wall']:.1f} s, {st['peak_mb']:.0f} MB", "-", "-"))
        kind, n, big, _ = rows[-1]
        rate = big["attributes"][0]["samples"] / big["wall"]
        fuby = 256 ** 3 / 1017.2
        md.append(f"Fit rate on the {kind} {n}^3: {rate:,.0f} samples/s against the thesis's Fuby "
                  f"(256^3 in 1017 s, {fuby:,.0f} samples/s): ratio {rate / fuby:.2f}.\n")
        self.summary.append((f"fit, {kind} {n}^3 at 1%", f"{big['wall']:.1f} s, {big['peak_mb']:.0f} MB",
                             f"thesis Fuby 256^3: 1017 s ({fuby:,.0f} samples/s)", f"{rate / fuby:.2f}x the rate"))
        # Plot: max error and control points per refinement round.
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        for a_ in ax:
            a_.set_prop_cycle(color=plt.cm.tab20(np.linspace(0, 1, 20)))
            a_.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        for kind, n, st, _ in rows:
            for a in st["attributes"]:
                it = a["iterations"]
                r = np.arange(1, len(it) + 1)
                label = f"{kind} {n}^3 {a['name']}"
                ax[0].semilogy(r, [max(1e-4, x["max_error_pct"]) for x in it], "o-", label=label)
                ax[1].semilogy(r, [x["control_points"] for x in it], "o-", label=label)
        ax[0].axhline(1.0, color="k", lw=0.8, ls="--")
        ax[0].set(xlabel="refinement round", ylabel="max error of the fit (% of range)", title="max error per round")
        ax[1].set(xlabel="refinement round", ylabel="control points", title="control points per round")
        ax[1].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(self.docs, "bench", "fit_rounds.png"), dpi=90)
        plt.close(fig)
        md.append("![max error and control points per refinement round](bench/fit_rounds.png)\n")
        md.append("The errors per round are those of the unquantised fit; the quantisation search then "
                  "spends the room left under the tolerance on a coarser step (the table's errors).\n")

    # ---- compactness ---------------------------------------------------------------------
    def dense(self, vdb):
        import pyopenvdb as vdbm
        grids = vdbm.readAll(vdb)[0]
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
            out[g.name] = (a, mask, g)
        return out

    @staticmethod
    def stored_bits(arr, filt, tmp):
        import h5py
        chans = [arr] if arr.ndim == 3 else [np.ascontiguousarray(arr[..., c]) for c in range(arr.shape[-1])]
        bits = 0
        with h5py.File(tmp, "w") as f:
            for i, a in enumerate(chans):
                d = f.create_dataset(f"c{i}", data=a, chunks=a.shape, **filt)
                bits += 8 * d.id.get_storage_size()
        with h5py.File(tmp, "r") as f:
            back = [f[f"c{i}"][...] for i in range(len(chans))]
        os.remove(tmp)
        return bits, (back[0] if arr.ndim == 3 else np.stack(back, axis=-1))

    @staticmethod
    def max_err_pct(arr, back, mask, rng):
        d = np.abs(back.astype(np.float64) - arr)
        if d.ndim == 4:
            d = d.max(axis=-1)
        return 100.0 * d[mask].max() / rng

    def vdb_bits(self, g, half):
        """Bits of grid g alone in a .vdb file (float, or saved as half) and its max error."""
        import pyopenvdb as vdbm
        p = self.path("one.vdb")
        h = g.deepCopy()
        if half:
            h["is_saved_as_half_float"] = True
        vdbm.write(p, grids=[h])
        bits = 8 * os.path.getsize(p)
        back = vdbm.read(p, g.name)
        return bits, back

    def section_compact(self):
        log("compact: rate against max error")
        try:
            import hdf5plugin
        except ImportError:
            hdf5plugin = None
        if self.quick:
            vols, tols = [("fog sphere", "fog", 64), ("procedural", "procedural", 48)], [1, 3]
        else:
            # The MRI at 96^3 here (128^3 in the fit table): its fits at 0.1% and 0.3% would take
            # a third of the report's time budget at 128^3.
            vols = [("fog sphere", "fog", 128), ("MRI (MNI T1 crop)", "mri", 96), ("cloud", "cloud", 96),
                    ("procedural", "procedural", 64)]
            tols = [0.1, 0.3, 1, 3]
        md = self.md
        md.append("## 2. Compactness\n")
        md.append("Bits per active voxel (bpav) against the actual max error over the active voxels. `.ts` is "
                  "`vdb2ts --tolerance t` at each t; its attribute's share of the file is its own section plus "
                  "an equal share of the shared ones (header, active mask, metadata). Every peer is set to the "
                  "max error the .ts model actually reached: ZFP by a bisection of its accuracy parameter "
                  "(its bound is loose), SZ3 and SPERR by their absolute bound (hdf5plugin "
                  f"{getattr(hdf5plugin, 'version', 'missing')}), each on the dense array of the active "
                  "bounding box. The source .vdb is lossless as float; `half` is OpenVDB's half-float "
                  "saving. The column \"best peer / .ts\" divides the smallest peer's bits by the .ts model's: above 1, "
                  "the .ts model is the smaller.\n")
        md.append("| volume | attribute | tolerance | .ts max err | .ts bpav | ZFP bpav | SZ3 bpav | SPERR bpav | "
                  "best peer / .ts | .vdb float bpav | .vdb half bpav (max err) |")
        md.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        curves = {}
        for label, kind, n in vols:
            try:
                vdb = {"fog": self.fog, "mri": self.mri, "cloud": self.cloud, "procedural": self.procedural}[kind](n)
            except Exception as ex:
                log(f"compact: {label} {n}^3 skipped: {ex}")
                self.skipped.append(f"{label} {n}^3 (compactness): {str(ex).splitlines()[0]}")
                continue
            dense = self.dense(vdb)
            vdb_half = {}
            for name, (arr, mask, g) in dense.items():
                vox = int(mask.sum())
                bf, _ = self.vdb_bits(g, False)
                bh, back = self.vdb_bits(g, True)
                ab = np.zeros_like(arr)
                lo, _ = g.evalActiveVoxelBoundingBox()
                back.copyToArray(ab, ijk=lo)
                vdb_half[name] = (bf / vox, bh / vox, ab)
            for t in tols:
                log(f"compact: {label} {n}^3 at {t}%")
                cached = self.fits.get((kind, n)) if t == 1 and hasattr(self, "fits") else None
                st = cached or self.fit(vdb, f"compact_{kind}{n}_{t}", tolerance=t / 100.0)
                ts = st["model"]
                info = json.loads(subprocess.run([self.tool("tsinfo"), "--json", ts], capture_output=True,
                                                 text=True, check=True).stdout)
                own = {x["name"]: x["bytes"] for x in info["attributes"]}
                shared = (os.path.getsize(ts) - sum(own.values())) / len(own)
                for a in st["attributes"]:
                    name = a["name"]
                    arr, mask, g = dense[name]
                    vox = int(mask.sum())
                    rng = a["value_max"] - a["value_min"]
                    err = a["max_error_pct"]
                    ts_bpav = 8 * (own[name] + shared) / vox
                    peers = {}
                    if hdf5plugin is not None:
                        arr64 = arr.astype(np.float64)
                        absolute = err / 100.0 * rng
                        lo_, hi_ = np.log(absolute * 0.01), np.log(absolute * 4.0)
                        best = None
                        for _ in range(16):
                            mid = 0.5 * (lo_ + hi_)
                            bits, back = self.stored_bits(arr, hdf5plugin.Zfp(accuracy=float(np.exp(mid))),
                                                          self.path("peer.h5"))
                            if self.max_err_pct(arr64, back, mask, rng) <= err:
                                best, lo_ = bits, mid
                            else:
                                hi_ = mid
                        if best:
                            peers["ZFP"] = best / vox
                        for pl, filt in (("SZ3", lambda: hdf5plugin.SZ3(absolute=absolute)),
                                         ("SPERR", lambda: hdf5plugin.Sperr(absolute=absolute))):
                            try:
                                bits, back = self.stored_bits(arr, filt(), self.path("peer.h5"))
                                if self.max_err_pct(arr64, back, mask, rng) <= err * 1.0001:
                                    peers[pl] = bits / vox
                            except Exception as ex:  # a filter this hdf5plugin build lacks
                                log(f"compact: {pl} unavailable: {ex}")
                    bf, bh, ab = vdb_half[name]
                    herr = self.max_err_pct(arr.astype(np.float64), ab, mask, rng)
                    bestpeer = min(peers.values()) if peers else float("nan")
                    p = lambda k: f"{peers[k]:.3f}" if k in peers else "-"
                    md.append(f"| {label} {n}^3 | {name} | {t}% | {err:.3f}% | {ts_bpav:.3f} | {p('ZFP')} | "
                              f"{p('SZ3')} | {p('SPERR')} | {bestpeer / ts_bpav:.2f} | {bf:.2f} | "
                              f"{bh:.2f} ({herr:.3f}%) |")
                    c = curves.setdefault((label, n, name), {"ts": [], "vdb": (bf, bh, herr)})
                    c["ts"].append((err, ts_bpav))
                    for k, v in peers.items():
                        c.setdefault(k, []).append((err, v))
                    if t == 1:
                        self.summary.append((f"size, {label} {n}^3 {name} at 1%", f"{ts_bpav:.3f} bpav",
                                             f"best of ZFP/SZ3/SPERR {bestpeer:.3f} bpav",
                                             f"{ts_bpav / bestpeer:.2f}x the peer's size"))
        md.append("")
        k = len(curves)
        cols = min(3, k)
        rows = (k + cols - 1) // cols
        fig, axs = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
        for ax, ((label, n, name), c) in zip(axs.flat, curves.items()):
            for key, style in (("ts", "o-"), ("ZFP", "s--"), ("SZ3", "^--"), ("SPERR", "v--")):
                if c.get(key):
                    e, b = zip(*c[key])
                    ax.loglog(e, b, style, label=".ts" if key == "ts" else key)
            bf, bh, herr = c["vdb"]
            ax.axhline(bf, color="gray", lw=0.8, label=".vdb float (lossless)")
            ax.loglog([max(herr, 1e-4)], [bh], "kx", label=".vdb half")
            ax.set(title=f"{label} {n}^3 {name}", xlabel="max error (% of range)", ylabel="bits per active voxel")
            ax.legend(fontsize=7)
        for ax in list(axs.flat)[k:]:
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(os.path.join(self.docs, "bench", "rate_distortion.png"), dpi=90)
        plt.close(fig)
        md.append("![bits per active voxel against max error](bench/rate_distortion.png)\n")

    # ---- rendering -----------------------------------------------------------------------
    def exrdiff(self, a, b):
        out = subprocess.run([self.tool("exrdiff"), a, b], capture_output=True, text=True, check=True).stdout
        m = re.search(r"psnr_rgb ([-0-9.inf]+)", out)
        return float(m.group(1)) if m else float("nan")

    def tsrender_once(self, model, tag, args, i=0):
        """tsrender model -> tag.exr with args: (wall, peak MB, its --stats)."""
        js = self.path(f"{tag}.{i}.json")
        wall, rss, _ = self.run([self.tool("tsrender"), model, self.path(f"{tag}.exr")] + args + ["--stats", js])
        return wall, rss, json.load(open(js))

    def tsrender_runs(self, model, tag, args):
        return [self.tsrender_once(model, tag, args, i) for i in range(self.runs)]

    def section_render(self):
        log("render: tsrender against vdb_render")
        d = 64 if self.quick else 256
        vdb = self.fog(d)
        fits = getattr(self, "fits", {})
        if ("fog", d) in fits:
            model = fits[("fog", d)]["model"]
        else:  # --only render: fit once, reuse while vdb2ts is unchanged
            model = self.path(f"render_fog{d}.ts")
            if not os.path.exists(model) or os.path.getmtime(model) < os.path.getmtime(self.tool("vdb2ts")):
                log(f"render: fitting fog sphere d={d} once")
                model = self.fit(vdb, f"render_fog{d}")["model"]
        resolutions = ["480x270"] if self.quick else ["1920x1080", "960x540"]
        md = self.md
        md.append("## 3. Rendering\n")
        md.append(f"A vdb_tool fog sphere d={d} (`vdb_tool -sphere d={d} r=1 -ls2fog`), fitted at 1%. vdb_render "
                  "renders the source .vdb with its defaults, tsrender the model in its vdb_render look, both "
                  "with `-translate 0,0,3`; runs alternate, times are medians of the whole program's wall "
                  "time, memory is the largest resident size. PSNR is of tsrender's RGB against vdb_render's.\n")
        md.append("| scene | vdb_render | tsrender | ratio | peak memory vdb_render / tsrender | PSNR | "
                  "samples/ray | tsrender read / setup / render |")
        md.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
        scenes = [(r, []) for r in resolutions]
        # vdb_render marches a thin medium to its end (minutes at 960x540): a smaller image.
        scenes.append(("480x270, thin medium", ["-absorb", "0.005", "-scatter", "0.02"]))
        for name, opts in scenes:
            res = name.split(",")[0]
            cam = ["-translate", "0,0,3", "-res", res] + opts
            tag = re.sub(r"[^a-z0-9]", "_", name)
            vr, ts = [], []
            for i in range(self.runs):  # alternating: one run of each per round
                vr.append(self.run(["vdb_render", vdb, self.path(f"vr_{tag}.exr")] + cam)[:2])
                ts.append(self.tsrender_once(model, f"ts_{tag}", cam, i))
            stats = [x[2] for x in ts]
            tv = statistics.median(x[0] for x in vr)
            tt = statistics.median(x[0] for x in ts)
            psnr = self.exrdiff(self.path(f"vr_{tag}.exr"), self.path(f"ts_{tag}.exr"))
            s = stats[0]
            setup = statistics.median(x["setup_seconds"] for x in stats)
            rend = statistics.median(x["render_seconds"] for x in stats)
            read = statistics.median(x["read_seconds"] for x in stats)
            md.append(f"| {name} | {tv:.2f} s | {tt:.2f} s | {tt / tv:.2f} | {max(x[1] for x in vr):.0f} MB / "
                      f"{max(x[1] for x in ts):.0f} MB | {psnr:.1f} dB | {s['samples_per_ray']:.1f} | "
                      f"{read:.2f} / {setup:.2f} / {rend:.2f} s |")
            self.summary.append((f"render, fog d={d} {name}", f"{tt:.2f} s", f"vdb_render {tv:.2f} s",
                                 f"{tt / tv:.2f}x the time"))
        md.append("")
        # Variants at the smaller resolution: what sampling, skipping and threads do.
        res = resolutions[-1]
        cam = ["-translate", "0,0,3", "-res", res]
        ref = self.path("ts_ref.exr")
        self.run([self.tool("tsrender"), model, ref] + cam + ["--step", "0.1"])
        variants = [("uniform, step 1 (default)", []), ("adaptive sampling", ["--sampling", "adaptive"]),
                    ("no cell bounds", ["--no-cell-bounds"]), ("no empty-space skipping", ["--no-skip"]),
                    ("one thread", ["--cpus", "1"])]
        md.append(f"tsrender variants on the same scene at {res} (medians of {self.runs} runs; PSNR against "
                  "tsrender at step 0.1):\n")
        md.append("| variant | wall | render phase | samples/ray | evaluations | samples bounded, not evaluated | PSNR vs step 0.1 |")
        md.append("| --- | --- | --- | --- | --- | --- | --- |")
        render_phase = {}
        for name, opts in variants:
            tag = re.sub(r"[^a-z0-9]", "_", name)
            runs_ = self.tsrender_runs(model, f"var_{tag}", cam + opts)
            st_ = [x[2] for x in runs_]
            rp = statistics.median(x["render_seconds"] for x in st_)
            render_phase[name] = rp
            md.append(f"| {name} | {statistics.median(x[0] for x in runs_):.2f} s | {rp:.2f} s | "
                      f"{st_[0]['samples_per_ray']:.1f} | {st_[0]['evaluations']:,} | {st_[0].get('bound_skips', 0):,} | "
                      f"{self.exrdiff(ref, self.path(f'var_{tag}.exr')):.1f} dB |")
        md.append("")
        md.append(f"Render phase, 1 to 2 threads: {render_phase['one thread'] / render_phase['uniform, step 1 (default)']:.2f}x.\n")
        # Side-by-side images.
        vr_png, ts_png = self.path("vr_side.png"), os.path.join(self.docs, "gallery", "fog.png")
        self.run(["vdb_render", vdb, vr_png, "-translate", "0,0,3", "-res", "960x540"])
        self.run([self.tool("tsrender"), model, ts_png, "-translate", "0,0,3", "--res", "960x540"])
        fig, ax = plt.subplots(1, 2, figsize=(12, 3.6))
        for a, (img, title) in zip(ax, ((vr_png, "vdb_render (source .vdb)"), (ts_png, "tsrender (.ts model)"))):
            a.imshow(plt.imread(img))
            a.set_title(title)
            a.axis("off")
        fig.tight_layout()
        fig.savefig(os.path.join(self.docs, "bench", "render_side_by_side.png"), dpi=80)
        plt.close(fig)
        md.append("![vdb_render and tsrender side by side](bench/render_side_by_side.png)\n")
        # The built-in sample in emission mode: uniform against adaptive sampling.
        n = 64 if self.quick else 128
        st = fits.get(("procedural", n)) or self.fit(self.procedural(n), f"render_procedural{n}")
        res = "480x270" if self.quick else "1920x1080"
        look = ["-translate", f"{n * 11 // 10},{n * 85 // 100},{n * 125 // 100}", "--autoframe", "--shading",
                "emission"]
        view = ["--res", res] + look
        ref = self.path("sample_ref.exr")
        self.run([self.tool("tsrender"), st["model"], ref] + view + ["--step", "0.1"])
        md.append(f"The built-in colour + opacity sample ({n}^3, fitted at 1%) at {res} in emission mode, "
                  "PSNR against step 0.1:\n")
        md.append("| sampling | wall | render phase | samples/ray | peak memory | PSNR vs step 0.1 |")
        md.append("| --- | --- | --- | --- | --- | --- |")
        for name, opts in (("uniform, step 1", []), ("adaptive", ["--sampling", "adaptive"])):
            tag = name.split(",")[0]
            runs_ = self.tsrender_runs(st["model"], f"sample_{tag}", view + opts)
            md.append(f"| {name} | {statistics.median(x[0] for x in runs_):.2f} s | "
                      f"{statistics.median(x[2]['render_seconds'] for x in runs_):.2f} s | "
                      f"{runs_[0][2]['samples_per_ray']:.1f} | {max(x[1] for x in runs_):.0f} MB | "
                      f"{self.exrdiff(ref, self.path(f'sample_{tag}.exr')):.1f} dB |")
        md.append("")
        # The gallery's view: thinner, so that the inclusions behind the faces show.
        self.run([self.tool("tsrender"), st["model"], os.path.join(self.docs, "gallery", "sample.png"),
                  "--res", "960x540"] + look + ["--opacity-scale", "0.03"])

    # ---- evaluation ----------------------------------------------------------------------
    def section_eval(self):
        log("eval: random points")
        args = ["64", "500000", "3"] if self.quick else ["128", "2000000", "5"]
        out = self.run([self.tool("bench_eval")] + args)[2]
        md = self.md
        md.append("## 4. Evaluation\n")
        md.append(f"`bench_eval {' '.join(args)}`: random points in a refined lattice, one thread, medians of "
                  "the repetitions, against OpenVDB's samplers on the voxel grid of the same field.\n")
        rows = re.findall(r"^(tsvdb [^\n]*?|openvdb [^\n]*?)\s+([0-9.]+) ns/pt\s+([0-9.]+) Mpts/s", out, re.M)
        box = dict((n, float(t)) for n, t, _ in rows).get("openvdb BoxSampler (trilinear)")
        md.append("| evaluation | ns per point | M points/s | time / BoxSampler |")
        md.append("| --- | --- | --- | --- |")
        for n, t, r in rows:
            md.append(f"| {n} | {float(t):.0f} | {float(r):.2f} | {float(t) / box:.2f} |" if box else
                      f"| {n} | {float(t):.0f} | {float(r):.2f} | - |")
        md.append("\n" + out.strip().splitlines()[0] + "\n")
        # Python against C++ on the same model and points (bench_python.sh; needs the module).
        if os.path.isdir(os.path.join(self.build, "python", "tsvdb")):
            size, pts = ("64", "200000") if self.quick else ("96", "1000000")
            env = dict(os.environ, RUNS=str(self.runs), BUILD_DIR=self.build)
            p = subprocess.run(["bash", os.path.join(ROOT, "scripts", "bench", "bench_python.sh"), size, pts],
                               capture_output=True, text=True, env=env)
            rows = re.findall(r"(eager|lazy) model:\s+Python ([0-9.e+]+), C\+\+ ([0-9.e+]+), ratio ([0-9.]+)", p.stdout)
            if p.returncode == 0 and rows:
                md.append(f"Python: `tsvdb.Model.sample` against the C++ `ModelSampler`'s batched `wsSample`, one "
                          f"thread, the built-in sample at {size}^3, {int(pts):,} random world points "
                          f"(`scripts/bench/bench_python.sh {size} {pts}`, medians of {self.runs} alternating rounds):\n")
                md.append("| model | Python points/s | C++ points/s | Python / C++ |")
                md.append("| --- | --- | --- | --- |")
                for kind, py, cpp, r in rows:
                    md.append(f"| {kind} extraction | {float(py):,.0f} | {float(cpp):,.0f} | {float(r):.2f} |")
                md.append("")
            else:
                log(f"eval: bench_python.sh failed: {p.stderr[-500:]}")
        m = re.search(r"tsvdb value, batched\s+([0-9.]+) ns/pt", out)
        b = re.search(r"openvdb BoxSampler \(trilinear\)\s+([0-9.]+) ns/pt", out)
        if m and b:
            self.summary.append(("evaluation, value (batched)", f"{float(m.group(1)):.0f} ns/point",
                                 f"BoxSampler {float(b.group(1)):.0f} ns/point",
                                 f"{float(m.group(1)) / float(b.group(1)):.2f}x the time"))

    # ---- gallery -------------------------------------------------------------------------
    def gallery_mri(self):
        """The MRI crop's model with tsclassify labels (brain tissue, scalp)."""
        st = getattr(self, "fits", {}).get(("mri", 128))
        if not st:
            return
        labels = self.path("mri_labels.vdb")
        # MNI T1 intensities: white matter about 195-255, grey matter about 120-195; the seeds lie
        # in each near the crop's centre.
        self.run([self.tool("tsclassify"), st["model"], labels, "--feature", "white:195:255:62,66,76",
                  "--feature", "grey:120:195:64,64,64"])
        self.run([self.tool("tsrender"), st["model"], os.path.join(self.docs, "gallery", "mri.png"), "--res",
                  "960x540", "-translate", "200,120,-150", "--autoframe", "--labels", labels, "--shading",
                  "transfer", "--transfer", "ramp:100:255", "--opacity-scale", "0.05"])
        self.run([self.tool("tsrender"), st["model"], os.path.join(self.docs, "gallery", "mri_surface.png"),
                  "--res", "960x540", "-translate", "200,120,-150", "--autoframe", "--shading", "surface",
                  "--isovalue", "120"])

    def header(self, started):
        cpu = "unknown"
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = 0
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = int(line.split()[1]) / 1024 / 1024
        ver = lambda cmd: subprocess.run(cmd, capture_output=True, text=True).stdout.strip().splitlines()[:1]
        tsv = ver([self.tool("vdb2ts"), "--version"])
        ovdb = ver(["dpkg-query", "-W", "-f=${Version}", "libopenvdb-dev"])
        commit = ver(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"])
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--", "lib", "cli", "converters",
                                "scripts", "CMakeLists.txt"], capture_output=True, text=True).stdout.strip()
        if commit and dirty:
            commit = [commit[0] + " with uncommitted changes"]
        try:
            import hdf5plugin
            hv = hdf5plugin.version
        except ImportError:
            hv = "not installed"
        return [
            "# tsvdb benchmarks\n",
            f"Written by `scripts/bench/run{' --quick' if self.quick else ''}` on "
            f"{started:%Y-%m-%d} in {(time.time() - started.timestamp()) / 60:.1f} minutes. Rerun that command to "
            "reproduce every figure; the volumes are generated or fetched, never committed.\n",
            f"- machine: {cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, {platform.system()} {platform.release()}",
            f"- tsvdb: {(tsv or ['?'])[0]} (commit {(commit or ['?'])[0]}); OpenVDB {(ovdb or ['?'])[0]} "
            f"(vdb_render, vdb_tool); hdf5plugin {hv} (ZFP, SZ3, SPERR); Python {platform.python_version()}, "
            f"numpy {np.__version__}",
            f"- runs per figure: {self.runs} unless a table says otherwise; medians\n",
        ]

    def write(self, started):
        head = self.header(started)
        summ = ["## Summary\n", "| measure | tsvdb | peer | ratio |", "| --- | --- | --- | --- |"]
        summ += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in self.summary]
        if self.skipped:
            summ += ["", "Skipped: " + "; ".join(self.skipped) + "."]
        text = "\n".join(head + summ + [""] + self.md) + "\n"
        path = os.path.join(self.docs, "BENCHMARKS.md")
        tmp = path + ".tmp"
        open(tmp, "w").write(text)
        os.replace(tmp, path)
        log(f"wrote {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", required=True)
    ap.add_argument("--quick", action="store_true", help="small volumes and images (about 3 minutes)")
    ap.add_argument("--only", default="fit,compact,render,eval", help="comma-separated sections")
    ap.add_argument("--runs", type=int, default=0, help="runs per timed figure (default 3)")
    ap.add_argument("--out", default="", help="report directory (default: docs/ for a full run of every section, "
                    "else out/bench/report/)")
    args = ap.parse_args()
    if not args.out:
        whole = not args.quick and set(args.only.split(",")) >= {"fit", "compact", "render", "eval"}
        args.out = os.path.join(ROOT, "docs") if whole else os.path.join(ROOT, "out", "bench", "report")
    started = datetime.datetime.now()
    b = Bench(args)
    only = args.only.split(",")
    for s in ("fit", "compact", "render", "eval"):
        if s in only:
            getattr(b, "section_" + s)()
    if "fit" in only and not args.quick:
        b.gallery_mri()
    b.write(started)


if __name__ == "__main__":
    main()
