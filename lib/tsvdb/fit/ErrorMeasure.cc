// SPDX-License-Identifier: Apache-2.0
/// @file ErrorMeasure.cc
/// @brief Errors of a model at the samples of a source: statistics of the source, the
/// measurement per cell, the tolerance check of the quantisation search and block errors.
#include <tsvdb/fit/FitDetail.h>

#include <tsvdb/Exception.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <optional>

namespace tsvdb {
namespace fit {

using namespace detail;

double SampleStats::range() const
{
    double r = 0.0;
    for (int c = 0; c < 3; ++c) r = std::max(r, vmax[c] - vmin[c]);
    return r > 0.0 ? r : 1.0;
}

SampleStats sampleStats(const SampleSource& src, const std::vector<double>& background)
{
    SampleStats s;
    const int ch = src.channels();
    for (int c = 0; c < 3; ++c) {
        s.vmin[c] = c < ch ? 1e300 : 0.0;
        s.vmax[c] = c < ch ? -1e300 : 0.0;
    }
    auto withBackground = [&] {
        for (int c = 0; c < ch && size_t(c) < background.size(); ++c) {
            s.vmin[c] = std::min(s.vmin[c], background[size_t(c)]);
            s.vmax[c] = std::max(s.vmax[c], background[size_t(c)]);
        }
    };
    auto cur = src.cursor();
    double v[3];
    for (const auto& box : src.regions())
        for (auto it = box.beginZYX(); it; ++it) {
            if (!cur->at(*it, v)) continue;
            bool finite = true;
            for (int c = 0; c < ch; ++c) finite = finite && std::isfinite(v[c]);
            if (!finite) {
                if (s.nonFinite++ == 0) s.firstNonFinite = *it;
                continue;
            }
            ++s.count;
            for (int c = 0; c < ch; ++c) {
                s.vmin[c] = std::min(s.vmin[c], v[c]);
                s.vmax[c] = std::max(s.vmax[c], v[c]);
            }
        }
    if (s.count == 0)
        for (int c = 0; c < 3; ++c) s.vmin[c] = s.vmax[c] = 0.0;
    else
        withBackground();
    return s;
}

namespace {

/// measureError, stopping (and returning nothing) at the first sample whose error (as a float
/// fraction of @a range, as the per-cell maxima are kept) is not at most @a abortAbove.
std::optional<ErrorStats> measure(const model::Attribute& attr, const SampleSource& src, double range, bool threaded,
                                  const std::vector<int32_t>* sameAs, const ErrorStats* previous, double abortAbove)
{
    const TLattice& lat = attr.lattice();
    const IntBox dom = lat.domain();
    const int ch = attr.channels();
    const size_t ncell = lat.cellCount();
    if (sameAs && (sameAs->size() != ncell || !previous))
        throw ValueError("measureError: the cell correspondence does not match the lattice");
    ErrorStats out;
    out.cellMaxError.assign(ncell, 0.0f);
    out.cellSum.assign(ncell, 0.0);
    out.cellSq.assign(ncell, 0.0);
    out.cellCount.assign(ncell, 0);
    std::vector<double>& cellSum = out.cellSum;
    std::vector<double>& cellSq = out.cellSq;
    std::vector<uint64_t>& cellCount = out.cellCount;
    // Root by root (a root's cells are consecutive and share its cell lists), each cell's
    // samples through a Streamer: the model's elements are extracted, evaluated and
    // forgotten (kept, they would take gigabytes at millions of control points); a cell of a
    // few samples (1-voxel cells hold one) is evaluated from its anchors without extraction.
    std::atomic<bool> above{false};
    forRange(size_t(lat.rootCount()), threaded, 1, [&](size_t b, size_t e) {
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field(), true);
        CellSamples cs;
        for (size_t root = b; root < e && !above.load(std::memory_order_relaxed); ++root)
            for (size_t c = lat.rootCells(root).first; c < lat.rootCells(root).second; ++c) {
                if (sameAs && (*sameAs)[c] >= 0) {
                    const size_t o = size_t((*sameAs)[c]);
                    out.cellMaxError[c] = previous->cellMaxError[o];
                    cellSum[c] = previous->cellSum[o];
                    cellSq[c] = previous->cellSq[o];
                    cellCount[c] = previous->cellCount[o];
                    continue;
                }
                cs.gather(lat.cellBox(c), dom, *cur, stream, ch);
                const std::vector<openvdb::Vec3d>& pts = cs.pts;
                const std::vector<double>&q = cs.q, &val = cs.val;
                float mx = 0.0f;
                double sum = 0.0, sq = 0.0;
                for (size_t i = 0; i < pts.size(); ++i) {
                    const double em = sampleError(val, q, i, ch, &sq);
                    sum += em;
                    mx = std::max(mx, float(em / range));
                }
                out.cellMaxError[c] = mx;
                cellSum[c] = sum;
                cellSq[c] = sq;
                cellCount[c] = pts.size();
                if (!(double(mx) <= abortAbove)) {
                    above = true;
                    break;
                }
            }
    });
    if (above) return std::nullopt;
    double sum = 0.0, sq = 0.0, mx = 0.0;
    for (size_t c = 0; c < ncell; ++c) {
        sum += cellSum[c];
        sq += cellSq[c];
        out.samples += cellCount[c];
        mx = std::max(mx, double(out.cellMaxError[c]));
    }
    out.maxError = mx;
    if (out.samples) {
        out.meanError = sum / double(out.samples) / range;
        out.rmse = std::sqrt(sq / double(out.samples * uint64_t(ch)));
    }
    return out;
}

} // namespace

ErrorStats measureError(const model::Attribute& attr, const SampleSource& src, double range, bool threaded,
                        const std::vector<int32_t>* sameAs, const ErrorStats* previous)
{
    return *measure(attr, src, range, threaded, sameAs, previous, std::numeric_limits<double>::infinity());
}

std::optional<ErrorStats> measureErrorWithin(const model::Attribute& attr, const SampleSource& src, double range,
                                             double tolerance, bool threaded)
{
    return measure(attr, src, range, threaded, nullptr, nullptr, tolerance);
}

bool errorWithin(const model::Attribute& attr, const SampleSource& src, double range, double tolerance,
                 const std::vector<uint32_t>& cells, bool threaded, size_t* visited)
{
    const TLattice& lat = attr.lattice();
    const IntBox dom = lat.domain();
    const int ch = attr.channels();
    std::atomic<bool> above{false};
    std::atomic<size_t> count{0};
    // The first cells alone (usually those with the largest errors), then the rest in ranges.
    auto visit = [&](size_t b, size_t e) {
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field(), true);
        CellSamples cs;
        for (size_t i = b; i < e && !above.load(std::memory_order_relaxed); ++i) {
            const uint32_t c = cells[i];
            if (c >= lat.cellCount()) throw ValueError("errorWithin: a cell index beyond the lattice");
            cs.gather(lat.cellBox(c), dom, *cur, stream, ch);
            count.fetch_add(1, std::memory_order_relaxed);
            for (size_t k = 0; k < cs.pts.size(); ++k)
                // Rounded as measureError rounds its per-cell maxima, so that a step passing
                // here is also within the tolerance by the statistics reported for it.
                if (!(double(float(sampleError(cs.val, cs.q, k, ch) / range)) <= tolerance)) {
                    above = true;
                    break;
                }
        }
    };
    const size_t head = std::min(cells.size(), kErrorWithinSerialHead);
    visit(0, head);
    if (!above && head < cells.size())
        forRange(cells.size() - head, threaded, 64, [&](size_t b, size_t e) { visit(head + b, head + e); });
    if (visited) *visited = count;
    return !above;
}

std::vector<float> blockErrors(const model::Attribute& attr, const SampleSource& src, double range,
                               const model::ActiveBlocks& blocks, bool threaded)
{
    const std::vector<Coord> sorted = blocks.sortedBlocks();
    std::vector<float> out(sorted.size(), 0.0f);
    const int ch = attr.channels();
    const double inv = range > 0.0 ? 1.0 / range : 0.0;
    forRange(sorted.size(), threaded, 256, [&](size_t b, size_t e) { // a Streamer per range
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field(), true); // extracts nothing into the model
        std::vector<openvdb::Vec3d> pts;
        std::vector<double> q, val;
        std::vector<uint8_t> inside;
        double v[3];
        for (size_t i = b; i < e; ++i) {
            const openvdb::CoordBBox bb = blocks.blockBox(sorted[i]);
            pts.clear();
            q.clear();
            for (auto it = bb.begin(); it; ++it)
                if (cur->at(*it, v)) {
                    pts.emplace_back((*it)[0], (*it)[1], (*it)[2]);
                    q.insert(q.end(), v, v + ch);
                }
            if (pts.empty()) continue;
            val.resize(pts.size() * size_t(ch));
            inside.resize(pts.size());
            stream.values(pts.data(), pts.size(), val.data(), inside.data());
            double sum = 0.0;
            for (size_t k = 0; k < pts.size(); ++k) sum += sampleError(val, q, k, ch);
            out[i] = float(sum / double(pts.size()) * inv);
        }
    });
    return out;
}

namespace detail {

/// blockErrors from the per-cell sums of the measurement @a err of @a attr: a cell whose
/// sample positions lie in one block adds its sums to that block; the samples of the others
/// (cells larger than a block, or on the domain's upper faces, which also hold the positions
/// of the next block) are evaluated again, one by one. Saves blockErrors' full pass.
std::vector<float> blockErrorsFromCells(const model::Attribute& attr, const SampleSource& src, double range,
                                        const model::ActiveBlocks& blocks, const ErrorStats& err, bool threaded)
{
    const TLattice& lat = attr.lattice();
    if (err.cellSum.size() != lat.cellCount() || err.cellCount.size() != lat.cellCount())
        return blockErrors(attr, src, range, blocks, threaded);
    const std::vector<Coord> sorted = blocks.sortedBlocks();
    auto indexOf = [&sorted](const Coord& b) -> int64_t {
        const auto it = std::lower_bound(sorted.begin(), sorted.end(), b);
        return it != sorted.end() && *it == b ? int64_t(it - sorted.begin()) : -1;
    };
    const IntBox dom = lat.domain();
    std::vector<double> sum(sorted.size(), 0.0);
    std::vector<uint64_t> count(sorted.size(), 0);
    std::vector<uint32_t> spanning;
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        if (err.cellCount[c] == 0) continue;
        const IntBox cb = lat.cellBox(c);
        Coord last;
        for (int a = 0; a < 3; ++a) last[a] = cb.hi[a] == dom.hi[a] ? cb.hi[a] : cb.hi[a] - 1;
        const Coord b = blocks.blockOf(cb.lo);
        if (b != blocks.blockOf(last)) {
            spanning.push_back(uint32_t(c));
            continue;
        }
        const int64_t i = indexOf(b);
        if (i < 0) return blockErrors(attr, src, range, blocks, threaded); // samples outside the blocks
        sum[size_t(i)] += err.cellSum[c];
        count[size_t(i)] += err.cellCount[c];
    }
    // The spanning cells' samples: errors in parallel (fixed chunks), added in cell order.
    const int ch = attr.channels();
    constexpr size_t kCells = 256;
    const size_t chunks = (spanning.size() + kCells - 1) / kCells;
    std::vector<std::vector<std::pair<int64_t, double>>> found(chunks); // (block, error) per sample
    forRange(chunks, threaded, 1, [&](size_t b, size_t e) {
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field(), true);
        CellSamples cs;
        for (size_t k = b; k < e; ++k)
            for (size_t s = k * kCells; s < std::min(spanning.size(), (k + 1) * kCells); ++s) {
                cs.gather(lat.cellBox(spanning[s]), dom, *cur, stream, ch);
                for (size_t i = 0; i < cs.pts.size(); ++i)
                    found[k].emplace_back(indexOf(blocks.blockOf(Coord::round(cs.pts[i]))), sampleError(cs.val, cs.q, i, ch));
            }
    });
    for (const auto& list : found)
        for (const auto& [i, em] : list) {
            if (i < 0) return blockErrors(attr, src, range, blocks, threaded);
            sum[size_t(i)] += em;
            ++count[size_t(i)];
        }
    const double inv = range > 0.0 ? 1.0 / range : 0.0;
    std::vector<float> out(sorted.size(), 0.0f);
    for (size_t i = 0; i < sorted.size(); ++i)
        if (count[i]) out[i] = float(sum[i] / double(count[i]) * inv);
    return out;
}

} // namespace detail
} // namespace fit
} // namespace tsvdb
