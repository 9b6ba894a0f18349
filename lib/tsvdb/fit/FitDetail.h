// SPDX-License-Identifier: Apache-2.0
/// @file FitDetail.h
/// @brief Internal to lib/tsvdb/fit (not installed): helpers shared by the fit's parts, the
/// normal equations (NormalEquations.cc), the error measurement (ErrorMeasure.cc), the local
/// refinement (LocalRefinement.cc) and the adaptive fit (Fitter.cc).
#pragma once

#include <tsvdb/fit/Fitter.h>
#include <tsvdb/lattice/TLattice.h>
#include <tsvdb/model/BezierField.h>
#include <tsvdb/util/Parallel.h>

#include <tbb/enumerable_thread_specific.h>

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstring>
#include <vector>

namespace tsvdb {
namespace fit {
namespace detail {

using Clock = std::chrono::steady_clock;
using lattice::Coord;
using lattice::IntBox;
using lattice::TLattice;
using util::forRange;

/// Integer sample positions of a box along one axis: lo..hi-1, plus hi on the domain's upper face.
inline void axisPositions(int32_t lo, int32_t hi, int32_t domainHi, std::vector<int32_t>& out)
{
    out.clear();
    for (int32_t x = lo; x < hi; ++x) out.push_back(x);
    if (hi == domainHi) out.push_back(hi);
}

/// Hand the heap's free pages back to the system (glibc keeps freed blocks below its mmap
/// threshold, which rises with use, so the transient pieces of a pass would otherwise stay
/// resident beside the structures that follow).
void returnFreedMemory();

/// f(b) for every anchor b coupled with anchor a (b <= a only, with @a lowerOnly), a itself
/// included: those sharing an element with a. Anchors a and b share an element exactly when
/// their open support boxes overlap: an element is never cut by the knots of an anchor
/// covering its cell, so an element meeting both supports lies in both, and an overlap holds
/// the interior of an element. The candidates b are in the anchor lists of the roots a's
/// support meets; b is taken in the root holding the low corner of the overlap only, so once
/// (and without a seen array). Needs no element anchor lists.
template <typename F> void forEachCoupled(const TLattice& lat, size_t a, bool lowerOnly, F&& f)
{
    const lattice::IntBox& sa = lat.support(a);
    const int32_t rs = lat.rootSize();
    lat.forEachRootMeeting(sa, [&](size_t root) {
        // The root's box: the overlap's low corner lies inside the domain and below its upper
        // faces, so "in the root's half-open box" is rootIndexAt(lo) == root, without divisions.
        const lattice::Coord rlo = lat.rootBox(root).lo;
        for (const uint32_t* it = lat.rootAnchorsBegin(root); it != lat.rootAnchorsEnd(root); ++it) {
            if (lowerOnly && *it > a) break; // root lists ascend
            const lattice::IntBox& sb = lat.support(*it);
            bool take = true;
            for (int ax = 0; ax < 3; ++ax) {
                const int32_t lo = std::max(sa.lo[ax], sb.lo[ax]);
                take = take && lo < std::min(sa.hi[ax], sb.hi[ax]) && lo >= rlo[ax] && lo < rlo[ax] + rs;
            }
            if (take) f(*it);
        }
    });
}

/// forEachCoupled for many anchors, faster: the supports of every root's anchors are copied
/// once into arrays beside the roots' anchor lists, relative to the root's corner (16 bits,
/// clamped), so that the overlap tests run branch-free over a root's list and vectorise, and
/// only the couplings found are visited. Same anchors, in the same order. Shared by threads
/// (read only); forEach needs a per-thread scratch.
class CoupledAnchors {
public:
    CoupledAnchors(const TLattice& lat, bool threaded) : mLat(&lat)
    {
        if (lat.rootSize() > 16384) return; // beyond 16 bits: forEachCoupled
        mArrays = true;
        const size_t nroot = size_t(lat.rootCount());
        const size_t total = size_t(lat.rootAnchorsEnd(nroot - 1) - lat.rootAnchorsBegin(0));
        for (int ax = 0; ax < 3; ++ax) {
            mLo[ax].resize(total);
            mHi[ax].resize(total);
        }
        const uint32_t* base = lat.rootAnchorsBegin(0);
        forRange(nroot, threaded, 16, [&](size_t b, size_t e) {
            for (size_t r = b; r < e; ++r) {
                const lattice::Coord rlo = lat.rootBox(r).lo;
                for (const uint32_t* it = lat.rootAnchorsBegin(r); it != lat.rootAnchorsEnd(r); ++it) {
                    const lattice::IntBox& sb = lat.support(*it);
                    const size_t i = size_t(it - base);
                    for (int ax = 0; ax < 3; ++ax) {
                        mLo[ax][i] = clamp16(sb.lo[ax] - rlo[ax]);
                        mHi[ax][i] = clamp16(sb.hi[ax] - rlo[ax]);
                    }
                }
            }
        });
    }
    template <typename F> void forEach(size_t a, bool lowerOnly, std::vector<uint8_t>& flags, F&& f) const
    {
        if (!mArrays) return forEachCoupled(*mLat, a, lowerOnly, f);
        const lattice::IntBox sa = mLat->support(a);
        const int32_t rs = mLat->rootSize();
        const uint32_t* base = mLat->rootAnchorsBegin(0);
        mLat->forEachRootMeeting(sa, [&](size_t root) {
            const uint32_t* ids = mLat->rootAnchorsBegin(root);
            const uint32_t* end = mLat->rootAnchorsEnd(root);
            const size_t m = size_t((lowerOnly ? std::upper_bound(ids, end, uint32_t(a)) : end) - ids);
            const size_t o = size_t(ids - base);
            const lattice::Coord rlo = mLat->rootBox(root).lo;
            flags.resize((m + 7) & ~size_t(7));
            uint8_t* flag = flags.data();
            // Relative to the root's corner; the overlap's low corner must lie in [0, rs).
            const int32_t a0 = std::clamp(sa.lo[0] - rlo[0], -1, rs), b0 = std::clamp(sa.hi[0] - rlo[0], -1, rs + 1);
            const int32_t a1 = std::clamp(sa.lo[1] - rlo[1], -1, rs), b1 = std::clamp(sa.hi[1] - rlo[1], -1, rs + 1);
            const int32_t a2 = std::clamp(sa.lo[2] - rlo[2], -1, rs), b2 = std::clamp(sa.hi[2] - rlo[2], -1, rs + 1);
            const int16_t *lx = mLo[0].data() + o, *ly = mLo[1].data() + o, *lz = mLo[2].data() + o;
            const int16_t *hx = mHi[0].data() + o, *hy = mHi[1].data() + o, *hz = mHi[2].data() + o;
            for (size_t i = 0; i < m; ++i) {
                const int32_t ox = std::max(a0, int32_t(lx[i])), oy = std::max(a1, int32_t(ly[i])),
                              oz = std::max(a2, int32_t(lz[i]));
                const bool t = (ox < std::min(b0, int32_t(hx[i]))) & (oy < std::min(b1, int32_t(hy[i]))) &
                               (oz < std::min(b2, int32_t(hz[i]))) & (ox >= 0) & (ox < rs) & (oy >= 0) & (oy < rs) &
                               (oz >= 0) & (oz < rs);
                flag[i] = uint8_t(t);
            }
            for (size_t i = m; i < flags.size(); ++i) flag[i] = 0;
            for (size_t w = 0; w < flags.size(); w += 8) {
                uint64_t bits;
                std::memcpy(&bits, flag + w, 8);
                while (bits) {
                    const int byte = __builtin_ctzll(bits) >> 3;
                    f(ids[w + size_t(byte)]);
                    bits &= ~(uint64_t(0xff) << (8 * byte));
                }
            }
        });
    }

private:
    // Clamping keeps every test's outcome: the coordinates compared with [0, rs) and with
    // each other lie in [-1, rs + 1] after clamping the row's side too.
    static int16_t clamp16(int32_t v) { return int16_t(std::clamp(v, -1, 32767)); }
    const TLattice* mLat;
    bool mArrays = false;
    std::vector<int16_t> mLo[3], mHi[3];
};

/// Grow @a rings rings of coupled anchors (forEachCoupled) around @a frontier: take(b) decides
/// whether anchor b joins (and records it), returning whether it did; each ring's new anchors
/// are the next one's frontier. Stops early once stop() holds. The coupled anchors of the
/// frontier are found in parallel (chunks of it, each keeping those that @a candidate, read
/// only, admits, each once); take() then runs serially over them, chunk by chunk, and stop()
/// is checked after each wave of chunks.
/// A ring is the same set as a serial pass gives, whatever the thread count (only the order of
/// the anchors within a ring may differ from it).
template <typename Candidate, typename Take, typename Stop>
void growRings(const TLattice& lat, std::vector<uint32_t> frontier, int rings, bool threaded, Candidate&& candidate,
               Take&& take, Stop&& stop)
{
    constexpr size_t kChunk = 2048, kWave = 32; // stop() is checked after each wave of chunks
    tbb::enumerable_thread_specific<std::vector<uint64_t>> stamps;
    uint64_t stampBase = 0; // one per ring: chunk numbers restart
    std::vector<uint32_t> next;
    std::vector<std::vector<uint32_t>> found;
    for (int ring = 0; ring < rings && !frontier.empty() && !stop(); ++ring) {
        next.clear();
        const size_t chunks = (frontier.size() + kChunk - 1) / kChunk;
        found.assign(chunks, {});
        ++stampBase;
        for (size_t w0 = 0; w0 < chunks && !stop(); w0 += kWave) {
            const size_t w1 = std::min(chunks, w0 + kWave);
            forRange(w1 - w0, threaded, 1, [&](size_t b, size_t e) {
                // Neighbouring frontier anchors share most neighbours: a chunk keeps each once
                // (stamped with the chunk's number in this thread's array).
                std::vector<uint64_t>& stamp = stamps.local();
                if (stamp.empty()) stamp.assign(lat.anchorCount(), 0);
                for (size_t k = w0 + b; k < w0 + e; ++k) {
                    const uint64_t mark = (stampBase << 32) | (k + 1);
                    for (size_t i = k * kChunk; i < std::min(frontier.size(), (k + 1) * kChunk); ++i)
                        forEachCoupled(lat, frontier[i], false, [&](uint32_t c) {
                            if (stamp[c] == mark || !candidate(c)) return;
                            stamp[c] = mark;
                            found[k].push_back(c);
                        });
                }
            });
            for (size_t k = w0; k < w1; ++k) {
                for (uint32_t c : found[k])
                    if (take(c)) next.push_back(c);
                std::vector<uint32_t>().swap(found[k]);
            }
        }
        frontier.swap(next);
    }
}

/// The anchors of @a block that may couple with an anchor outside it for which @a outside(b)
/// holds: those in a root's anchor list that also holds such an anchor. Two coupled anchors
/// both meet the root that holds the low corner of their supports' overlap (forEachCoupled),
/// so the block's other anchors couple with none of them, and growRings from the result
/// gives the same ring as from the whole block. In the order of @a block.
template <typename Outside>
std::vector<uint32_t> blockBoundary(const TLattice& lat, const std::vector<uint32_t>& block, Outside&& outside,
                                    bool threaded)
{
    std::vector<uint8_t> in(lat.anchorCount(), 0), edge(lat.anchorCount(), 0);
    for (uint32_t a : block) in[a] = 1;
    const size_t nroot = size_t(lat.rootCount());
    std::vector<uint8_t> mixed(nroot, 0);
    forRange(nroot, threaded, 64, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r) {
            bool out = false, inside = false;
            const uint32_t* end = lat.rootAnchorsEnd(r);
            for (const uint32_t* it = lat.rootAnchorsBegin(r); it != end && !(out && inside); ++it) {
                out = out || (!in[*it] && outside(*it));
                inside = inside || in[*it];
            }
            mixed[r] = out && inside;
        }
    });
    for (size_t r = 0; r < nroot; ++r)
        if (mixed[r])
            for (const uint32_t* it = lat.rootAnchorsBegin(r); it != lat.rootAnchorsEnd(r); ++it) edge[*it] = in[*it];
    std::vector<uint32_t> out;
    for (uint32_t a : block)
        if (edge[a]) out.push_back(a);
    return out;
}

/// Error of the model at sample @a i: the largest |model - data| over its @a ch channels;
/// adds the channels' squared differences to @a sq where given.
inline double sampleError(const std::vector<double>& val, const std::vector<double>& q, size_t i, int ch,
                          double* sq = nullptr)
{
    double em = 0.0;
    for (int c = 0; c < ch; ++c) {
        const double d = val[i * size_t(ch) + size_t(c)] - q[i * size_t(ch) + size_t(c)];
        em = std::max(em, std::abs(d));
        if (sq) *sq += d * d;
    }
    return em;
}

/// The samples of one cell (integer positions lo..hi-1, plus hi on the domain's upper faces)
/// and the model's values there, through a Streamer; the arrays are kept from cell to cell.
struct CellSamples {
    std::vector<openvdb::Vec3d> pts;
    std::vector<double> q, val; ///< data and model values, pts.size() x channels
    std::vector<uint8_t> inside;
    std::vector<int32_t> pos[3];
    void gather(const IntBox& cb, const IntBox& dom, SampleSource::Cursor& cur,
                model::BezierField::Streamer& stream, int ch)
    {
        for (int a = 0; a < 3; ++a) axisPositions(cb.lo[a], cb.hi[a], dom.hi[a], pos[a]);
        pts.clear();
        q.clear();
        double v[3];
        for (int32_t z : pos[2])
            for (int32_t y : pos[1])
                for (int32_t x : pos[0])
                    if (cur.at(Coord(x, y, z), v)) {
                        pts.emplace_back(x, y, z);
                        q.insert(q.end(), v, v + ch);
                    }
        val.resize(pts.size() * size_t(ch));
        inside.resize(pts.size());
        stream.values(pts.data(), pts.size(), val.data(), inside.data());
    }
};

/// The anchors whose closed support meets a region of @a src that may hold samples (ascending):
/// the others see no sample, so the data term does not depend on them. Regions are VDB leaves
/// and tiles, which are sampled at every voxel, so this is exact for grid sources (a superset
/// where a view drops samples). Deterministic.
std::vector<uint32_t> anchorsNearSamples(const TLattice& lat, const SampleSource& src, bool threaded);

/// The least-squares solve (NormalEquations.cc) on all anchors, or on @a free only with the
/// others held at their values in @a guess, sweeping over spatial blocks of
/// FitOptions::solveBlockSize unknowns where there are more.
std::vector<double> solveInBlocks(const TLattice& lat, const SampleSource& src, double sigma,
                                  const std::vector<double>& guess, const FitOptions& opts, double valueRange,
                                  const std::vector<uint32_t>* free);

/// blockErrors from the per-cell sums of a measurement (ErrorMeasure.cc).
std::vector<float> blockErrorsFromCells(const model::Attribute& attr, const SampleSource& src, double range,
                                        const model::ActiveBlocks& blocks, const ErrorStats& err, bool threaded);

} // namespace detail
} // namespace fit
} // namespace tsvdb
