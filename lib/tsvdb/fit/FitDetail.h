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

/// forEachCoupled for many anchors, faster, as the same set of anchors (in another order).
///
/// Small anchors (a support of at most 4 voxels on every axis: a cubic function at 1-voxel
/// spacing, the bulk of a refined lattice) are indexed by the low corner of their support in
/// a grid of 8^3-corner blocks, held only where such corners are. A small anchor b can overlap
/// the support of a only when its low corner lies in (sa.lo - 4, sa.hi) on every axis, so a
/// small anchor a finds its small partners among at most 7^3 grid cells, instead of testing
/// every anchor of the roots its support meets (about 1,300 per 8^3 root of 1-voxel cells,
/// on each of the up to 8 roots); between two unit anchors (supports of exactly 4) those
/// cells hold only partners, so where a block holds unit anchors alone no test is made. Its
/// large partners, and every partner of a large anchor,
/// come from the roots' anchor lists (the large anchors' own lists for a small a), with
/// their supports copied once into arrays relative to the root's corner (16 bits, clamped),
/// so that those overlap tests run branch-free and vectorise; a partner is taken in the root
/// holding the overlap's low corner only, so once. Shared by threads (read only); forEach
/// needs a per-thread scratch.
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
        buildSmallIndex(threaded);
    }

    /// Whether the small anchors are indexed by their supports' corners (most anchors are small).
    bool indexed() const { return mGrid; }

    /// Whether forEach(a) gives a's coupled anchors almost in ascending order (a small anchor
    /// of an indexed lattice: by the corners of their supports, with a few exceptions near
    /// the domain's faces and T-junctions), else in runs (one per root).
    bool nearlySorted(size_t a) const { return mGrid && mSmall[a]; }

    /// Per-thread scratch of forEach.
    struct Scratch {
        std::vector<uint8_t> flags;
        std::vector<uint32_t> large;
    };

    template <typename F> void forEach(size_t a, bool lowerOnly, Scratch& scratch, F&& f) const
    {
        if (!mArrays) return forEachCoupled(*mLat, a, lowerOnly, f);
        const lattice::IntBox sa = mLat->support(a);
        if (mGrid && mSmall[a]) {
            // The large partners first (few), sorted, then merged into the walk over the grid,
            // whose small anchors come nearly in ascending order (by their supports' corners).
            std::vector<uint32_t>& large = scratch.large;
            large.clear();
            mLat->forEachRootMeeting(sa, [&](size_t root) {
                const uint32_t* ids = mLargeIds.data() + mLargeAt[root];
                const uint32_t* end = mLargeIds.data() + mLargeAt[root + 1];
                const size_t m = size_t((lowerOnly ? std::upper_bound(ids, end, uint32_t(a)) : end) - ids);
                scanList(sa, root, ids, m, mLargeAt[root], mLargeLo, mLargeHi, scratch.flags,
                         [&](uint32_t b) { large.push_back(b); });
            });
            std::sort(large.begin(), large.end());
            size_t next = 0;
            forEachSmallNear(sa, a, lowerOnly, [&](uint32_t b) {
                while (next < large.size() && large[next] < b) f(large[next++]);
                f(b);
            });
            while (next < large.size()) f(large[next++]);
            return;
        }
        const uint32_t* base = mLat->rootAnchorsBegin(0);
        mLat->forEachRootMeeting(sa, [&](size_t root) {
            const uint32_t* ids = mLat->rootAnchorsBegin(root);
            const uint32_t* end = mLat->rootAnchorsEnd(root);
            const size_t m = size_t((lowerOnly ? std::upper_bound(ids, end, uint32_t(a)) : end) - ids);
            scanList(sa, root, ids, m, size_t(ids - base), mLo, mHi, scratch.flags, f);
        });
    }

private:
    /// The largest support edge (voxels) of an anchor held in the grid.
    static constexpr int32_t kSmallEdge = 4;
    /// mSmall of a unit anchor: a real anchor whose support is its position +- 2 on every axis
    /// (a cubic at 1-voxel spacing). Two such anchors overlap exactly when their corners are
    /// less than kSmallEdge apart on every axis, a corner holds at most one of them, and along
    /// a line of corners they ascend in anchor order (their positions share x and y). Other
    /// small anchors are 1, large ones 0.
    static constexpr uint8_t kUnit = 2;

    /// f(b) for the anchors b of @a ids (@a m of them; their supports at @a o of @a lo, @a hi)
    /// whose support overlaps @a sa with the overlap's low corner in @a root.
    template <typename F>
    void scanList(const lattice::IntBox& sa, size_t root, const uint32_t* ids, size_t m, size_t o,
                  const std::vector<int16_t> (&lo)[3], const std::vector<int16_t> (&hi)[3], std::vector<uint8_t>& flags,
                  F&& f) const
    {
        const int32_t rs = mLat->rootSize();
        const lattice::Coord rlo = mLat->rootBox(root).lo;
        flags.resize((m + 7) & ~size_t(7));
        uint8_t* flag = flags.data();
        // Relative to the root's corner; the overlap's low corner must lie in [0, rs).
        const int32_t a0 = std::clamp(sa.lo[0] - rlo[0], -1, rs), b0 = std::clamp(sa.hi[0] - rlo[0], -1, rs + 1);
        const int32_t a1 = std::clamp(sa.lo[1] - rlo[1], -1, rs), b1 = std::clamp(sa.hi[1] - rlo[1], -1, rs + 1);
        const int32_t a2 = std::clamp(sa.lo[2] - rlo[2], -1, rs), b2 = std::clamp(sa.hi[2] - rlo[2], -1, rs + 1);
        const int16_t *lx = lo[0].data() + o, *ly = lo[1].data() + o, *lz = lo[2].data() + o;
        const int16_t *hx = hi[0].data() + o, *hy = hi[1].data() + o, *hz = hi[2].data() + o;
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
    }

    /// f(b) for the small anchors b (b <= a with @a lowerOnly) whose support overlaps @a sa:
    /// their low corners lie in (sa.lo - kSmallEdge, sa.hi) on every axis.
    template <typename F> void forEachSmallNear(const lattice::IntBox& sa, size_t a, bool lowerOnly, F&& f) const
    {
        int32_t lo[3], hi[3]; // grid coordinates, inclusive
        const bool unit = mSmall[a] == kUnit;
        for (int ax = 0; ax < 3; ++ax) {
            lo[ax] = std::max(sa.lo[ax] - kSmallEdge + 1 - mDomain.lo[ax], 0);
            hi[ax] = std::min(sa.hi[ax] - 1 - mDomain.lo[ax], mExtent[ax] - 1);
        }
        for (int32_t x = lo[0]; x <= hi[0]; ++x)
            for (int32_t y = lo[1]; y <= hi[1]; ++y)
                for (int32_t z = lo[2]; z <= hi[2];) {
                    const size_t blk = (size_t(x >> 3) * mBlocks[1] + size_t(y >> 3)) * mBlocks[2] + size_t(z >> 3);
                    const int32_t zEnd = std::min(hi[2], (z | 7));
                    const int32_t at = mBlockAt[blk];
                    if (at >= 0) {
                        const uint32_t* cell = mCellStart.data() + size_t(at) * 513 + size_t(((x & 7) << 6) | ((y & 7) << 3));
                        const uint32_t k0 = cell[z & 7], k1 = cell[(zEnd & 7) + 1];
                        if (unit && mBlockUnit[size_t(at)]) {
                            // Unit anchors only (kUnit): every one overlaps a, ascending along z.
                            for (uint32_t k = k0; k < k1; ++k) {
                                const uint32_t b = mCellIds[k];
                                if (lowerOnly && b > a) break;
                                f(b);
                            }
                            z = zEnd + 1;
                            continue;
                        }
                        for (uint32_t k = k0; k < k1; ++k) {
                            const uint32_t b = mCellIds[k];
                            if (lowerOnly && b > a) continue;
                            const lattice::IntBox& sb = mLat->support(b);
                            if (std::max(sa.lo[0], sb.lo[0]) < std::min(sa.hi[0], sb.hi[0]) &&
                                std::max(sa.lo[1], sb.lo[1]) < std::min(sa.hi[1], sb.hi[1]) &&
                                std::max(sa.lo[2], sb.lo[2]) < std::min(sa.hi[2], sb.hi[2]))
                                f(b);
                        }
                    }
                    z = zEnd + 1;
                }
    }

    /// The grid of the small anchors' support corners and the large anchors' root lists.
    /// Serial passes over the anchors in order: the same index for any thread count.
    void buildSmallIndex(bool threaded)
    {
        const TLattice& lat = *mLat;
        const size_t n = lat.anchorCount();
        mDomain = lat.domain();
        for (int ax = 0; ax < 3; ++ax) {
            mExtent[ax] = mDomain.hi[ax] - mDomain.lo[ax];
            mBlocks[ax] = size_t(mExtent[ax] + 7) / 8;
        }
        mSmall.assign(n, 0);
        size_t smallCount = 0;
        const std::vector<lattice::Anchor>& anchors = lat.anchors();
        const bool positions = anchors.size() == n;
        forRange(n, threaded, 1 << 16, [&](size_t b, size_t e) {
            for (size_t i = b; i < e; ++i) {
                const lattice::IntBox& sb = lat.support(i);
                bool small = true, unit = positions && !anchors[i].isPhantom();
                for (int ax = 0; ax < 3; ++ax) {
                    small = small && sb.hi[ax] - sb.lo[ax] <= kSmallEdge && sb.lo[ax] >= mDomain.lo[ax] &&
                            sb.hi[ax] <= mDomain.hi[ax];
                    unit = unit && sb.hi[ax] - sb.lo[ax] == kSmallEdge && sb.lo[ax] == anchors[i].position[ax] - 2;
                }
                mSmall[i] = small ? (unit ? kUnit : uint8_t(1)) : uint8_t(0);
            }
        });
        for (uint8_t v : mSmall) smallCount += v != 0;
        // Worth it only where most anchors are small (a refined lattice).
        if (smallCount < n / 4) return;
        const size_t nblk = mBlocks[0] * mBlocks[1] * mBlocks[2];
        mBlockAt.assign(nblk, -1);
        auto cellOf = [&](const lattice::IntBox& sb, size_t& blk, size_t& local) {
            const int32_t x = sb.lo[0] - mDomain.lo[0], y = sb.lo[1] - mDomain.lo[1], z = sb.lo[2] - mDomain.lo[2];
            blk = (size_t(x >> 3) * mBlocks[1] + size_t(y >> 3)) * mBlocks[2] + size_t(z >> 3);
            local = size_t(((x & 7) << 6) | ((y & 7) << 3) | (z & 7));
        };
        size_t blk, local;
        for (size_t i = 0; i < n; ++i)
            if (mSmall[i]) {
                cellOf(lat.support(i), blk, local);
                mBlockAt[blk] = 0;
            }
        int32_t used = 0;
        for (int32_t& v : mBlockAt)
            if (v == 0) v = used++;
        mBlockUnit.assign(size_t(used), 1); // whether each small anchor of the block is a unit one
        for (size_t i = 0; i < n; ++i)
            if (mSmall[i] && mSmall[i] != kUnit) {
                cellOf(lat.support(i), blk, local);
                mBlockUnit[size_t(mBlockAt[blk])] = 0;
            }
        // Per block 512 cell starts and the end; counts first, then prefix sums, then the ids.
        mCellStart.assign(size_t(used) * 513, 0);
        for (size_t i = 0; i < n; ++i)
            if (mSmall[i]) {
                cellOf(lat.support(i), blk, local);
                ++mCellStart[size_t(mBlockAt[blk]) * 513 + local + 1];
            }
        uint32_t run = 0;
        for (size_t b = 0; b < size_t(used); ++b) {
            uint32_t* c = mCellStart.data() + b * 513;
            c[0] = run;
            for (size_t k = 1; k <= 512; ++k) c[k] = (run += c[k]);
        }
        mCellIds.resize(smallCount);
        std::vector<uint32_t> fill(size_t(used) * 512);
        for (size_t b = 0; b < size_t(used); ++b)
            std::copy(mCellStart.begin() + ptrdiff_t(b * 513), mCellStart.begin() + ptrdiff_t(b * 513 + 512),
                      fill.begin() + ptrdiff_t(b * 512));
        for (size_t i = 0; i < n; ++i) // ascending within each cell
            if (mSmall[i]) {
                cellOf(lat.support(i), blk, local);
                mCellIds[fill[size_t(mBlockAt[blk]) * 512 + local]++] = uint32_t(i);
            }
        // The large anchors of each root's list, with their supports beside them.
        const size_t nroot = size_t(lat.rootCount());
        const uint32_t* base = lat.rootAnchorsBegin(0);
        mLargeAt.assign(nroot + 1, 0);
        for (size_t r = 0; r < nroot; ++r) {
            size_t c = 0;
            for (const uint32_t* it = lat.rootAnchorsBegin(r); it != lat.rootAnchorsEnd(r); ++it) c += !mSmall[*it];
            mLargeAt[r + 1] = mLargeAt[r] + c;
        }
        mLargeIds.resize(mLargeAt[nroot]);
        for (int ax = 0; ax < 3; ++ax) {
            mLargeLo[ax].resize(mLargeAt[nroot]);
            mLargeHi[ax].resize(mLargeAt[nroot]);
        }
        forRange(nroot, threaded, 64, [&](size_t b, size_t e) {
            for (size_t r = b; r < e; ++r) {
                size_t out = mLargeAt[r];
                for (const uint32_t* it = lat.rootAnchorsBegin(r); it != lat.rootAnchorsEnd(r); ++it) {
                    if (mSmall[*it]) continue;
                    const size_t i = size_t(it - base);
                    mLargeIds[out] = *it;
                    for (int ax = 0; ax < 3; ++ax) {
                        mLargeLo[ax][out] = mLo[ax][i];
                        mLargeHi[ax][out] = mHi[ax][i];
                    }
                    ++out;
                }
            }
        });
        mGrid = true;
    }

    // Clamping keeps every test's outcome: the coordinates compared with [0, rs) and with
    // each other lie in [-1, rs + 1] after clamping the row's side too.
    static int16_t clamp16(int32_t v) { return int16_t(std::clamp(v, -1, 32767)); }
    const TLattice* mLat;
    bool mArrays = false;
    std::vector<int16_t> mLo[3], mHi[3];
    // The small anchors' grid (mGrid): per block of 8^3 corners its index in mCellStart (-1:
    // none), per such block 513 starts into mCellIds (x, then y, then z fastest).
    bool mGrid = false;
    lattice::IntBox mDomain;
    int32_t mExtent[3] = {0, 0, 0};
    size_t mBlocks[3] = {0, 0, 0};
    std::vector<uint8_t> mSmall, mBlockUnit;
    std::vector<int32_t> mBlockAt;
    std::vector<uint32_t> mCellStart, mCellIds;
    // Per root, its large anchors (ascending) and their supports relative to its corner.
    std::vector<size_t> mLargeAt;
    std::vector<uint32_t> mLargeIds;
    std::vector<int16_t> mLargeLo[3], mLargeHi[3];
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
