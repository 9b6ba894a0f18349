// SPDX-License-Identifier: Apache-2.0
/// @file Fitter.cc
/// @brief The adaptive fit of one attribute (fitAttribute): solve, measure, refine, warm start,
/// quantise. The solves are in NormalEquations.cc, the measurements in ErrorMeasure.cc.
#include <tsvdb/fit/Fitter.h>
#include <tsvdb/fit/FitDetail.h>
#include <tsvdb/fit/Quantise.h>

#include <tsvdb/Exception.h>

#include <algorithm>
#include <chrono>
#include <iterator>
#include <cmath>
#include <cstdio>
#include <memory>
#include <optional>
#include <string>

namespace tsvdb {
namespace fit {

using namespace detail;

void throwIfCancelled(const FitOptions& opts)
{
    if (opts.cancel && opts.cancel()) throw Cancelled("fit cancelled");
}

std::vector<uint32_t> detail::anchorsNearSamples(const TLattice& lat, const SampleSource& src, bool threaded)
{
    // Leaf-sized regions as a sorted list of 8^3 block keys; larger ones (tiles) as boxes. With
    // many large regions, every anchor counts (the test would cost more than it saves).
    constexpr int kLog = 3;
    constexpr size_t kMaxBoxes = 64;
    const IntBox dom = lat.domain();
    auto blockKey = [](int32_t bx, int32_t by, int32_t bz) {
        return (uint64_t(uint32_t(bx)) << 42) | (uint64_t(uint32_t(by)) << 21) | uint64_t(uint32_t(bz));
    };
    auto key = [&](int32_t x, int32_t y, int32_t z) {
        return blockKey((x - dom.lo[0]) >> kLog, (y - dom.lo[1]) >> kLog, (z - dom.lo[2]) >> kLog);
    };
    std::vector<uint64_t> blocks;
    std::vector<openvdb::CoordBBox> boxes;
    const openvdb::CoordBBox domBox(openvdb::Coord(dom.lo[0], dom.lo[1], dom.lo[2]),
                                    openvdb::Coord(dom.hi[0], dom.hi[1], dom.hi[2]));
    for (openvdb::CoordBBox r : src.regions()) {
        r.intersect(domBox);
        if (r.empty()) continue;
        const openvdb::Coord d = r.dim();
        if (d[0] <= (1 << kLog) && d[1] <= (1 << kLog) && d[2] <= (1 << kLog)) {
            // At most two blocks per axis.
            for (int32_t z : {r.min()[2], r.max()[2]})
                for (int32_t y : {r.min()[1], r.max()[1]})
                    for (int32_t x : {r.min()[0], r.max()[0]}) blocks.push_back(key(x, y, z));
        } else {
            boxes.push_back(r);
        }
    }
    std::vector<uint32_t> out;
    const size_t na = lat.anchorCount();
    if (boxes.size() > kMaxBoxes) {
        out.resize(na);
        for (size_t a = 0; a < na; ++a) out[a] = uint32_t(a);
        return out;
    }
    std::sort(blocks.begin(), blocks.end());
    blocks.erase(std::unique(blocks.begin(), blocks.end()), blocks.end());
    std::vector<uint8_t> near(na, 0);
    forRange(na, threaded, 4096, [&](size_t b, size_t e) {
        for (size_t a = b; a < e; ++a) {
            const IntBox& sb = lat.support(a);
            int32_t lo[3], hi[3];
            bool empty = false;
            for (int ax = 0; ax < 3; ++ax) {
                lo[ax] = std::max(sb.lo[ax], dom.lo[ax]);
                hi[ax] = std::min(sb.hi[ax], dom.hi[ax]);
                empty = empty || lo[ax] > hi[ax];
            }
            if (empty) continue;
            bool found = false;
            for (const auto& r : boxes) {
                bool meets = true;
                for (int ax = 0; ax < 3; ++ax) meets = meets && r.min()[ax] <= hi[ax] && lo[ax] <= r.max()[ax];
                if ((found = meets)) break;
            }
            // The blocks of the support: a block in the list holds a region that may meet the
            // support only in part, so this is a superset (as it should err).
            for (int32_t z = (lo[2] - dom.lo[2]) >> kLog; !found && z <= (hi[2] - dom.lo[2]) >> kLog; ++z)
                for (int32_t y = (lo[1] - dom.lo[1]) >> kLog; !found && y <= (hi[1] - dom.lo[1]) >> kLog; ++y)
                    for (int32_t x = (lo[0] - dom.lo[0]) >> kLog; !found && x <= (hi[0] - dom.lo[0]) >> kLog; ++x)
                        found = std::binary_search(blocks.begin(), blocks.end(), blockKey(x, y, z));
            near[a] = found;
        }
    });
    for (size_t a = 0; a < na; ++a)
        if (near[a]) out.push_back(uint32_t(a));
    return out;
}

model::Attribute fitAttribute(const std::string& name, const SampleSource& src, const std::vector<double>& background,
                              const model::TSplineVolume& domainModel, const FitOptions& userOptions)
{
    const auto t0 = Clock::now();
    if (userOptions.quantise && !(userOptions.fitShare > 0.0 && userOptions.fitShare <= 1.0))
        throw ValueError("fit share must be in (0, 1]");
    // With quantisation the fit aims for its share of the tolerance; the rest goes to the step.
    FitOptions opts = userOptions;
    if (opts.quantise) opts.tolerance *= opts.fitShare;
    const int ch = src.channels();
    const model::AttributeType type = ch == 3 ? model::AttributeType::Vec3 : model::AttributeType::Float;
    if (opts.initialCell < 1 || (opts.initialCell & (opts.initialCell - 1)))
        throw ValueError("initial cell size " + std::to_string(opts.initialCell) + " is not a power of two");
    if (!(opts.tolerance > 0.0)) throw ValueError("tolerance must be positive");
    if (!(opts.smoothing >= 0.0)) throw ValueError("smoothing must be >= 0");

    throwIfCancelled(opts);
    const SampleStats ss = sampleStats(src, background);
    if (ss.nonFinite)
        throw ValueError("grid '" + name + "' has " + std::to_string(ss.nonFinite) + " NaN/Inf voxels (first at [" +
                         std::to_string(ss.firstNonFinite[0]) + "," + std::to_string(ss.firstNonFinite[1]) + "," +
                         std::to_string(ss.firstNonFinite[2]) + "])");
    if (ss.count == 0) throw ValueError("grid '" + name + "' has no samples (no active voxels)");
    if (!(opts.valueRange >= 0.0) || !std::isfinite(opts.valueRange)) throw ValueError("value range must be >= 0");
    const double range = opts.valueRange > 0.0 ? opts.valueRange : ss.range();

    lattice::TLattice lat = domainModel.makeLattice();
    lat.refineUniform(opts.initialCell);
    const auto tLocal = Clock::now();
    if (opts.localRefinement) {
        const size_t firstNew = lat.nodes().size(); // a uniform octree is graded
        const size_t n = refineByLocalFit(lat, src, background, opts.tolerance * range, opts.minCell, opts.threaded);
        if (opts.graded) lat.balance(firstNew);
        if (opts.log) {
            char line[128];
            std::snprintf(line, sizeof(line), "local refinement: %zu cells split in %.2f s", n,
                          std::chrono::duration<double>(Clock::now() - tLocal).count());
            opts.log(line);
        }
    }
    lat.build(false); // no element anchor lists: the solves and the lazy model use the cells'
    throwIfCancelled(opts);
    if (opts.localRefinement && opts.widenFinestBands) {
        const auto tWiden = Clock::now();
        const size_t firstNew = lat.nodes().size();
        const size_t n = widenFinestBands(lat, src, background, 0.0, opts.minCell, opts.threaded);
        if (n) {
            if (opts.graded) lat.balance(firstNew);
            lat.build(false);
        }
        if (opts.log) {
            char line[128];
            std::snprintf(line, sizeof(line), "finest bands widened: %zu cells split in %.2f s", n,
                          std::chrono::duration<double>(Clock::now() - tWiden).count());
            opts.log(line);
        }
    }
    // Made with the first solve's values: a constant attribute here would be extracted once for
    // nothing (seconds at millions of control points).
    std::optional<model::Attribute> current;
    std::vector<double> guess(lat.anchorCount() * size_t(ch));
    {
        // Start from a quasi-interpolant of the data: per axis (-f(t1) + 8 f(t2) - f(t3)) / 6
        // at the anchor's inner knots, which reproduces cubics on uniform knots, so CG mostly
        // has the interfaces left to resolve. Where a knot repeats (domain boundary) or a
        // sample is missing: the nearest sample to the Greville point, or else the background
        // (what the volume holds where it has no samples). Anchors without data are moved
        // only by the weak thin-plate term, so CG corrects their start slowly: starting them
        // at mid-range about doubles the CG iterations, for the same errors.
        const double wq[3] = {-1.0 / 6.0, 8.0 / 6.0, -1.0 / 6.0};
        forRange(lat.anchorCount(), opts.threaded, 1024, [&](size_t b, size_t e) {
            auto cur = src.cursor();
            double v[3], acc[3];
            for (size_t a = b; a < e; ++a) {
                const lattice::Anchor& an = lat.anchors()[a];
                bool ok = true;
                for (int ax = 0; ax < 3; ++ax)
                    ok = ok && an.knots[ax][1] < an.knots[ax][2] && an.knots[ax][2] < an.knots[ax][3];
                if (ok) {
                    acc[0] = acc[1] = acc[2] = 0.0;
                    for (int k = 0; k < 3 && ok; ++k)
                        for (int j = 0; j < 3 && ok; ++j)
                            for (int i = 0; i < 3; ++i) {
                                if (!cur->dataAt(Coord(an.knots[0][1 + i], an.knots[1][1 + j], an.knots[2][1 + k]), v)) {
                                    ok = false;
                                    break;
                                }
                                const double w = wq[i] * wq[j] * wq[k];
                                for (int c = 0; c < ch; ++c) acc[c] += w * v[c];
                            }
                }
                if (!ok) {
                    const openvdb::Vec3d g = lat.greville(a);
                    const bool s = cur->dataAt(Coord(int32_t(std::lround(g[0])), int32_t(std::lround(g[1])),
                                                 int32_t(std::lround(g[2]))), v);
                    for (int c = 0; c < ch; ++c) acc[c] = s ? v[c] : background[size_t(c)];
                }
                for (int c = 0; c < ch; ++c) guess[a * size_t(ch) + size_t(c)] = acc[c];
            }
        });
    }

    model::FitStats stats;
    stats.valid = true;
    stats.sampleCount = ss.count;
    stats.valueMin = *std::min_element(ss.vmin, ss.vmin + ch);
    stats.valueMax = *std::max_element(ss.vmax, ss.vmax + ch);
    stats.tolerance = userOptions.tolerance;
    stats.smoothing = opts.smoothing;

    std::unique_ptr<model::Attribute> best;
    ErrorStats bestErr;
    std::vector<uint32_t> freeAnchors; // after a refinement: the anchors a local solve updates
    // After a refinement with a local solve: per cell of the new lattice, the cell of the
    // previous one with the same box and the same functions over it (or -1), so that the
    // measurement takes its statistics from the previous round's (prevErr).
    std::vector<int32_t> sameAs;
    ErrorStats prevErr;
    // Anchors whose support holds no sample are not solved for: the data do not see them, and
    // only the weak thin-plate term would move them, which is what makes CG slow (the modes it
    // corrects last); they keep their start, the background (or after a refinement, the model
    // at their Greville points). The freed anchors are the others, or with a local solve those
    // of its free set.
    auto unknownsOf = [&](const std::vector<uint32_t>& freeSet, std::vector<uint32_t>& out) {
        const std::vector<uint32_t> near = anchorsNearSamples(lat, src, opts.threaded);
        out.clear();
        if (freeSet.empty()) {
            if (near.size() < lat.anchorCount()) out = near;
            return near.size() < lat.anchorCount();
        }
        std::set_intersection(freeSet.begin(), freeSet.end(), near.begin(), near.end(), std::back_inserter(out));
        return true;
    };
    std::vector<uint32_t> unknowns;
    for (int it = 1; it <= std::max(1, opts.maxIterations); ++it) {
        const auto ti = Clock::now();
        const bool restricted = opts.holdUnsampledAnchors && unknownsOf(freeAnchors, unknowns);
        std::vector<double> values =
            restricted ? (unknowns.empty() ? guess : solveInBlocks(lat, src, opts.smoothing, guess, opts, range, &unknowns))
                       : solveInBlocks(lat, src, opts.smoothing, guess, opts, range,
                                       freeAnchors.empty() ? nullptr : &freeAnchors);
        if (restricted && opts.log) {
            char line[160];
            std::snprintf(line, sizeof(line), "%zu anchors without samples in their support held",
                          (freeAnchors.empty() ? lat.anchorCount() : freeAnchors.size()) - unknowns.size());
            opts.log(line);
        }
        throwIfCancelled(opts);
        const auto tExtract = Clock::now();
        // A lazy model, which extracts nothing until evaluated: the error measurement and the
        // next warm start stream its elements (BezierField::Streamer) from the cells' anchor
        // lists, so the lattice needs no element anchors and the model never holds its
        // elements. The lattice moves into the model (the next refinement starts from a copy).
        if (current)
            current->setLattice(std::move(lat), std::move(values), opts.threaded);
        else
            current.emplace(name, type, std::move(lat), background, std::move(values), model::Precision::Float32,
                            opts.threaded, model::Extraction::Lazy);
        model::Attribute& attr = *current;
        const auto tMeasure = Clock::now();
        ErrorStats err =
            measureError(attr, src, range, opts.threaded, sameAs.empty() ? nullptr : &sameAs, &prevErr);
        if (opts.log) {
            const size_t kept = size_t(std::count_if(sameAs.begin(), sameAs.end(), [](int32_t o) { return o >= 0; }));
            char line[160];
            std::snprintf(line, sizeof(line),
                          "model set up in %.2f s, error measurement %.2f s (%zu of %zu cells evaluated)",
                          std::chrono::duration<double>(tMeasure - tExtract).count(),
                          std::chrono::duration<double>(Clock::now() - tMeasure).count(),
                          attr.lattice().cellCount() - kept, attr.lattice().cellCount());
            opts.log(line);
        }
        sameAs.clear();
        model::IterationStats is;
        is.controlPoints = attr.lattice().anchorCount();
        is.maxError = err.maxError;
        is.meanError = err.meanError;
        is.seconds = std::chrono::duration<double>(Clock::now() - ti).count();
        stats.iterations.push_back(is);
        if (opts.progress) opts.progress(it, is);
        if (!best || err.maxError < bestErr.maxError) {
            best = std::make_unique<model::Attribute>(attr);
            bestErr.samples = err.samples; // the totals, and the per-cell sums for the block errors
            bestErr.maxError = err.maxError;
            bestErr.meanError = err.meanError;
            bestErr.rmse = err.rmse;
            bestErr.cellSum = err.cellSum;
            bestErr.cellCount = err.cellCount;
            if (opts.quantise) bestErr.cellMaxError = err.cellMaxError; // where quantisation may fail
        }
        if (err.maxError <= opts.tolerance || it == opts.maxIterations) break;
        throwIfCancelled(opts);

        // Refine: split every cell whose error exceeds the tolerance. A cell already at the
        // minimum size cannot improve by itself: split instead the coarser cells within four
        // of its widths (a 2-voxel neighbour's basis functions reach 4 voxels).
        std::vector<int32_t> marked;
        const lattice::TLattice& cur = attr.lattice();
        const double threshold = std::max(opts.markThreshold * opts.tolerance, opts.markFraction * err.maxError);
        for (size_t c = 0; c < cur.cellCount(); ++c) {
            if (!(err.cellMaxError[c] > threshold)) continue;
            const IntBox cb = cur.cellBox(c);
            const int32_t w = cb.extent()[0];
            if (w > opts.minCell) {
                marked.push_back(cur.cellNode(c));
                continue;
            }
            const IntBox around{cb.lo - Coord(4 * w), cb.hi + Coord(4 * w)};
            for (int32_t o : cur.cellsOverlapping(around))
                if (cur.cellBox(size_t(o)).extent()[0] > opts.minCell) marked.push_back(cur.cellNode(size_t(o)));
        }
        std::sort(marked.begin(), marked.end());
        marked.erase(std::unique(marked.begin(), marked.end()), marked.end());
        if (marked.empty()) break;
        const auto tRefine = Clock::now();
        lat = cur;
        // Only the new leaves need grading against their neighbours (cur is graded): a full
        // pass checks every leaf, however few cells were split.
        const size_t firstNew = lat.nodes().size();
        for (int32_t nd : marked) lat.split(nd);
        if (opts.graded) lat.balance(firstNew);
        lat.build(false);
        if (opts.log) {
            char line[128];
            std::snprintf(line, sizeof(line), "refinement: %zu cells split, lattice built in %.2f s", marked.size(),
                          std::chrono::duration<double>(Clock::now() - tRefine).count());
            opts.log(line);
        }
        // Warm start: anchors whose basis function did not change keep their solved values;
        // new or changed ones take the current model at their Greville points. The residual
        // then starts non-zero only near the refinement. (Logged with the free set's growth.)
        const auto tWarm = Clock::now();
        const size_t na = lat.anchorCount();
        guess.assign(na * size_t(ch), 0.0);
        const std::vector<double>& solved = attr.controlValues();
        std::vector<uint8_t> isFree(na, 0);
        std::vector<uint8_t> kept(cur.anchorCount(), 0); // old anchors with a same new one
        forRange(na, opts.threaded, 4096, [&](size_t b, size_t e) {
            for (size_t a = b; a < e; ++a) {
                const lattice::Anchor& an = lat.anchors()[a];
                const int64_t o = cur.findAnchor(an.position, an.phantom);
                const bool same = o >= 0 && cur.anchors()[size_t(o)].knots == an.knots;
                if (same) {
                    for (int c = 0; c < ch; ++c)
                        guess[a * size_t(ch) + size_t(c)] = solved[size_t(o) * size_t(ch) + size_t(c)];
                    kept[size_t(o)] = 1; // one new anchor per position: distinct bytes
                }
                isFree[a] = same ? 0 : 1;
            }
        });
        std::vector<uint32_t> frontier;
        for (size_t a = 0; a < na; ++a)
            if (isFree[a]) frontier.push_back(uint32_t(a));
        // The changed anchors start from the current model at their Greville points, streamed
        // (the model keeps no elements) in order of the current lattice's cells, so that each
        // range of them visits its own roots and cells.
        {
            std::vector<std::pair<int32_t, uint32_t>> byCell(frontier.size());
            forRange(frontier.size(), opts.threaded, 16384, [&](size_t b, size_t e) {
                for (size_t i = b; i < e; ++i) byCell[i] = {cur.cellAt(lat.greville(frontier[i])), frontier[i]};
            });
            std::sort(byCell.begin(), byCell.end());
            forRange(byCell.size(), opts.threaded, 16384, [&](size_t b, size_t e) {
                std::vector<openvdb::Vec3d> g(e - b);
                std::vector<double> val((e - b) * size_t(ch), 0.0);
                std::vector<uint8_t> inside(e - b);
                for (size_t i = b; i < e; ++i) g[i - b] = lat.greville(byCell[i].second);
                model::BezierField::Streamer(attr.field()).values(g.data(), g.size(), val.data(), inside.data());
                for (size_t i = b; i < e; ++i)
                    for (int c = 0; c < ch; ++c)
                        guess[size_t(byCell[i].second) * size_t(ch) + size_t(c)] = val[(i - b) * size_t(ch) + size_t(c)];
            });
        }
        const size_t changed = frontier.size();
        // The refit changes the model mostly near the refinement: solve for the new and
        // changed anchors and localRings rings of neighbours (anchors sharing an element)
        // around them, the rest held. Each ring spans about three knot intervals, over which a
        // least-squares spline's response to a local change decays about 50-fold.
        freeAnchors.clear();
        if (opts.localRings > 0) {
            // Most of the anchors free: solve globally. The rings only grow the free set, so
            // once it passes 80% they need not be grown further (growing them around millions
            // of changed anchors only to reach that decision takes long).
            size_t nFree = changed;
            auto most = [&] { return nFree * 5 > na * 4; };
            growRings(
                lat, std::move(frontier), opts.localRings, opts.threaded, [&](uint32_t b) { return !isFree[b]; },
                [&](uint32_t b) {
                    if (isFree[b]) return false;
                    isFree[b] = 1;
                    ++nFree;
                    return true;
                },
                most);
            if (!most())
                for (size_t a = 0; a < na; ++a)
                    if (isFree[a]) freeAnchors.push_back(uint32_t(a));
        }
        // A local solve changes the model only where the free anchors' functions are (and
        // where an old function was replaced): elsewhere the next measurement keeps this
        // one's statistics. Worth it when few anchors are free (marking costs a cell query
        // per anchor).
        if (!freeAnchors.empty() && freeAnchors.size() * 4 < na) {
            std::vector<uint8_t> dirty(lat.cellCount(), 0);
            for (uint32_t a : freeAnchors)
                for (int32_t c : lat.cellsOverlapping(lat.support(a))) dirty[size_t(c)] = 1;
            for (size_t o = 0; o < kept.size(); ++o)
                if (!kept[o])
                    for (int32_t c : lat.cellsOverlapping(cur.support(o))) dirty[size_t(c)] = 1;
            sameAs.assign(lat.cellCount(), -1);
            forRange(lat.cellCount(), opts.threaded, 4096, [&](size_t b, size_t e) {
                for (size_t c = b; c < e; ++c) {
                    if (dirty[c]) continue;
                    const IntBox cb = lat.cellBox(c);
                    const int32_t o = cur.cellAt(openvdb::Vec3d(0.5 * (cb.lo[0] + cb.hi[0]), 0.5 * (cb.lo[1] + cb.hi[1]),
                                                                 0.5 * (cb.lo[2] + cb.hi[2])));
                    if (o >= 0 && cur.cellBox(size_t(o)).lo == cb.lo && cur.cellBox(size_t(o)).hi == cb.hi)
                        sameAs[c] = o;
                }
            });
            prevErr = std::move(err);
        }
        if (opts.log) {
            char line[160];
            std::snprintf(line, sizeof(line), "warm start in %.2f s: %zu of %zu anchors changed, %s",
                          std::chrono::duration<double>(Clock::now() - tWarm).count(), changed, na,
                          freeAnchors.empty() ? "solving all" : (std::to_string(freeAnchors.size()) + " free").c_str());
            opts.log(line);
        }
    }
    if (opts.quantise) {
        const auto tq = Clock::now();
        const double fitMax = bestErr.maxError;
        QuantisationResult qr = quantiseWithinTolerance(*best, src, range, userOptions.tolerance, bestErr, opts.threaded,
                                                         opts.cancel);
        bestErr = std::move(qr.err);
        if (opts.log) {
            char line[256];
            std::snprintf(line, sizeof(line),
                          "quantised: step %.4g%% of the range (%d trials checking %llu cells of %zu%s; %.2f s): "
                          "max error %.4g%% -> %.4g%%",
                          100.0 * qr.step / range, qr.trials, (unsigned long long)qr.candidateCells,
                          best->lattice().cellCount(), qr.finalMeasurement ? ", and one measurement" : "",
                          std::chrono::duration<double>(Clock::now() - tq).count(), 100.0 * fitMax,
                          100.0 * bestErr.maxError);
            opts.log(line);
        }
    }
    stats.controlPoints = best->lattice().anchorCount();
    stats.maxError = bestErr.maxError;
    stats.meanError = bestErr.meanError;
    stats.rmse = bestErr.rmse;
    stats.toleranceReached = bestErr.maxError <= userOptions.tolerance;
    stats.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    best->setFitStats(stats);
    if (!domainModel.activeBlocks().empty())
        best->setBlockErrors(blockErrorsFromCells(*best, src, range, domainModel.activeBlocks(), bestErr, opts.threaded));
    return std::move(*best);
}

} // namespace fit
} // namespace tsvdb
