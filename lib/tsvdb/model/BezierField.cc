// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/BezierField.h>

#include <tsvdb/Exception.h>
#include <tsvdb/math/BSpline.h>

#include <tsvdb/util/Parallel.h>

#include <tbb/enumerable_thread_specific.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <mutex>
#include <thread>
#include <tuple>
#include <cstdlib>
#include <cstring>
#include <limits>

#include <sys/mman.h>
#include <stdexcept>

namespace tsvdb {
namespace model {

namespace {

// Accumulate the tricubic Bernstein coefficients of element e. w: 64 doubles (denominator),
// n: channels x 64 (numerators); either may be null.
//
// The Bernstein coefficients of an anchor's basis function on the element are the outer
// product bx (x) by (x) bz of its three cubic pieces. Anchors share pieces (an element has
// about ten distinct knot vectors per axis among its ~66 anchors), so each piece is computed
// once per distinct knot vector (by id), and anchors are summed into one 4x4 (x, y) slab
// per distinct z piece before the outer products with z.
/// Per axis, a small integer naming each anchor's knot vector (equal vectors, equal ids), so
/// that extraction deduplicates pieces by id instead of comparing knot vectors.
struct KnotIds {
    std::vector<uint32_t> id; // anchor * 3 + axis
    uint32_t count[3] = {0, 0, 0};
    std::vector<lattice::IntKnots> knots[3]; // per axis, by id: a small table (the anchors are large)
};

/// Knot vectors of one axis numbered in order of first appearance, through an open-addressing
/// table of id + 1 (0: empty), at most half full (lattices have a few thousand distinct knot
/// vectors per axis, so it stays in cache).
class KnotTable {
public:
    KnotTable() : mSlots(1024, 0) {}
    /// The id of @a k, numbered next if it is new.
    uint32_t id(const lattice::IntKnots& k)
    {
        size_t i = hash(k) & (mSlots.size() - 1);
        while (mSlots[i] != 0 && mKnots[mSlots[i] - 1] != k) i = (i + 1) & (mSlots.size() - 1);
        if (mSlots[i] != 0) return mSlots[i] - 1;
        mKnots.push_back(k);
        mSlots[i] = uint32_t(mKnots.size());
        if (2 * mKnots.size() > mSlots.size()) { // grow: reinsert every id
            mSlots.assign(2 * mSlots.size(), 0);
            for (size_t t = 0; t < mKnots.size(); ++t) {
                size_t j = hash(mKnots[t]) & (mSlots.size() - 1);
                while (mSlots[j] != 0) j = (j + 1) & (mSlots.size() - 1);
                mSlots[j] = uint32_t(t + 1);
            }
        }
        return uint32_t(mKnots.size() - 1);
    }
    /// The knot vectors by id.
    const std::vector<lattice::IntKnots>& knots() const { return mKnots; }

private:
    static size_t hash(const lattice::IntKnots& k)
    {
        uint64_t h = 1469598103934665603ull;
        for (int32_t v : k) h = (h ^ uint32_t(v)) * 1099511628211ull;
        return size_t(h ^ (h >> 29));
    }
    std::vector<uint32_t> mSlots;
    std::vector<lattice::IntKnots> mKnots;
};

KnotIds knotIds(const lattice::TLattice& lat, bool threaded)
{
    const auto& anchors = lat.anchors();
    const size_t na = anchors.size();
    KnotIds out;
    out.id.resize(na * 3);
    // Ids in order of first appearance, as one pass over the anchors would number them: fixed
    // anchor ranges number their knot vectors locally (in parallel, one read of the large
    // anchor array), then the ranges' tables are merged in range order, which meets every knot
    // vector first where that pass would, and the local ids are renumbered.
    constexpr size_t kRange = 131072;
    const size_t nr = (na + kRange - 1) / kRange;
    std::vector<std::array<KnotTable, 3>> local(nr);
    util::forRange(nr, threaded, 1, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r)
            for (size_t a = r * kRange; a < std::min(na, (r + 1) * kRange); ++a)
                for (int ax = 0; ax < 3; ++ax) out.id[a * 3 + size_t(ax)] = local[r][size_t(ax)].id(anchors[a].knots[ax]);
    });
    std::array<KnotTable, 3> global;
    std::vector<std::array<std::vector<uint32_t>, 3>> renumber(nr);
    for (size_t r = 0; r < nr; ++r)
        for (size_t ax = 0; ax < 3; ++ax)
            for (const lattice::IntKnots& k : local[r][ax].knots()) renumber[r][ax].push_back(global[ax].id(k));
    util::forRange(nr, threaded, 1, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r)
            for (size_t a = r * kRange; a < std::min(na, (r + 1) * kRange); ++a)
                for (size_t ax = 0; ax < 3; ++ax) out.id[a * 3 + ax] = renumber[r][ax][out.id[a * 3 + ax]];
    });
    for (size_t ax = 0; ax < 3; ++ax) {
        out.knots[ax] = global[ax].knots();
        out.count[ax] = uint32_t(out.knots[ax].size());
    }
    return out;
}

/// Per-thread scratch of extractElement: pieces of the element being extracted, and per axis
/// a slot per global knot id (stamped with the extraction call, so it is never cleared) giving the
/// id's piece index in O(1).
struct ExtractScratch {
    std::vector<std::array<double, 4>> piece[3];
    std::vector<double> acc;                    // per z piece: (1 + channels) x 16
    std::vector<uint64_t> slot[3];              // per knot id: call stamp << 16 | piece index
    math::CubicPieceCache pieces;               // the elements' Bernstein pieces
    std::vector<uint32_t> anchors;              // cellElementAnchors' scratch
    std::array<std::vector<int32_t>, 3> cuts;   // cellCuts' output
    uint64_t calls = 0;                         // extractions so far: the slot stamp
    uint64_t arenaNext = 0, arenaEnd = 0;       // lazy extraction: this thread's range of the arena
    explicit ExtractScratch(const KnotIds& ids)
    {
        for (int ax = 0; ax < 3; ++ax) slot[ax].assign(ids.count[ax], 0);
    }
};

/// The index in sc.piece[ax] of knot vector @a id's Bernstein piece over [lo, hi] of axis
/// @a ax, computed and appended on its first request with this @a stamp (@a added says so).
inline uint16_t pieceIndex(ExtractScratch& sc, const KnotIds& ids, int ax, uint32_t id, int32_t lo, int32_t hi,
                           uint64_t stamp, bool& added)
{
    uint64_t& slot = sc.slot[ax][id];
    added = (slot & ~uint64_t(0xffff)) != stamp;
    if (added) {
        slot = stamp | uint64_t(sc.piece[ax].size());
        sc.piece[ax].push_back(sc.pieces.piece(ids.knots[ax][id], lo, hi));
    }
    return uint16_t(slot & 0xffff);
}

void extractElement(const lattice::IntBox& eb, const uint32_t* first, const uint32_t* last,
                    const double* control, int channels, const KnotIds& ids, ExtractScratch& sc, double* w,
                    double* n)
{
    for (int ax = 0; ax < 3; ++ax) sc.piece[ax].clear();
    if (w) std::fill(w, w + 64, 0.0);
    if (n) std::fill(n, n + 64 * channels, 0.0);
    const uint64_t stamp = ++sc.calls << 16; // unique per call, also if an extraction is retried
    // One pass: sum p_a bx (x) by into one 4x4 slab per distinct z piece (a slab is added,
    // zeroed, when its z piece first appears), then one outer product with bz per slab: 16
    // multiply-adds per anchor and channel plus 64 per z piece, instead of 64 per anchor.
    const size_t slab = size_t(1 + channels) * 16; // denominator slab, then one per channel
    sc.acc.clear();
    for (const uint32_t* it = first; it != last; ++it) {
        uint16_t u3[3];
        const uint32_t* idp = ids.id.data() + size_t(*it) * 3;
        for (int ax = 0; ax < 3; ++ax) {
            bool added;
            u3[ax] = pieceIndex(sc, ids, ax, idp[ax], eb.lo[ax], eb.hi[ax], stamp, added);
            if (added && ax == 2) sc.acc.resize(sc.acc.size() + slab, 0.0);
        }
        const std::array<double, 4>& bx = sc.piece[0][u3[0]];
        const std::array<double, 4>& by = sc.piece[1][u3[1]];
        double xy[16];
        for (int j = 0; j < 4; ++j)
            for (int i = 0; i < 4; ++i) xy[i + 4 * j] = bx[size_t(i)] * by[size_t(j)];
        double* acc = sc.acc.data() + size_t(u3[2]) * slab;
        for (int q = 0; q < 16; ++q) acc[q] += xy[q];
        for (int c = 0; c < channels; ++c) {
            const double p = control[size_t(*it) * size_t(channels) + size_t(c)];
            double* ac = acc + 16 * (1 + c);
            for (int q = 0; q < 16; ++q) ac[q] += p * xy[q];
        }
    }
    const size_t nz = sc.piece[2].size();
    for (size_t g = 0; g < nz; ++g) {
        const std::array<double, 4>& bz = sc.piece[2][g];
        const double* a = sc.acc.data() + g * slab;
        for (int k = 0; k < 4; ++k) {
            const double z = bz[size_t(k)];
            if (w)
                for (int q = 0; q < 16; ++q) w[q + 16 * k] += a[q] * z;
            if (n)
                for (int c = 0; c < channels; ++c) {
                    const double* ac = a + 16 * (1 + c);
                    double* nc = n + 64 * c + 16 * k;
                    for (int q = 0; q < 16; ++q) nc[q] += ac[q] * z;
                }
        }
    }
}

bool isUnity(const double* w)
{
    for (int q = 0; q < 64; ++q)
        if (std::abs(w[q] - 1.0) > 1e-13) return false;
    return true;
}

/// Extract the elements of cell @a c into @a tmp, one block of (channels + 1) x 64 doubles
/// per element (numerators, then the denominator). @return whether any element is rational.
bool extractCell(const lattice::TLattice& lat, size_t c, const double* control, int channels,
                 const KnotIds& ids, ExtractScratch& sc, std::vector<double>& tmp)
{
    const lattice::CellElements& ce = lat.cellElements(c);
    const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
    const size_t stride = size_t(channels + 1) * 64;
    if (tmp.size() < n * stride) tmp.resize(n * stride);
    bool rat = false;
    for (size_t k = 0; k < n; ++k) {
        double* blk = tmp.data() + k * stride;
        const size_t e = ce.firstElement + k;
        extractElement(lat.elementBox(e), lat.elementAnchorsBegin(e), lat.elementAnchorsEnd(e), control, channels, ids, sc,
                       blk + 64 * channels, blk);
        rat = rat || !isUnity(blk + 64 * channels);
    }
    return rat;
}

/// Store @a n element blocks of @a tmp (as extractCell lays them out) at @a dst, @a values
/// coefficients per element (the numerators, plus the denominator if it is stored) every
/// @a stride coefficients, as T.
template <typename T>
void storeElements(const std::vector<double>& tmp, size_t n, int channels, size_t values, size_t stride, uint8_t* dst)
{
    const size_t src = size_t(channels + 1) * 64;
    T* out = reinterpret_cast<T*>(dst);
    for (size_t k = 0; k < n; ++k)
        for (size_t q = 0; q < values; ++q) out[k * stride + q] = T(tmp[k * src + q]);
}

template <typename T> struct Basis {
    T b[3][3][4]; // axis, derivative order, Bernstein index
};

// Sum_{ijk} c_ijk Bx_d(i) By_e(j) Bz_f(k) for all d+e+f <= Order.
// out: 0 v, 1 x, 2 y, 3 z, 4 xx, 5 yy, 6 zz, 7 xy, 8 xz, 9 yz (derivatives in local s).
// Coefficients are x fastest (c[i + 4 j + 16 k]): z is contracted first, over contiguous
// layers of 16 (which vectorises), then y over rows of 4, then x.
template <int Order, typename T>
inline void contract(const T* c, const Basis<T>& B, T* out)
{
    const auto& bx = B.b[0];
    const auto& by = B.b[1];
    const auto& bz = B.b[2];
    T tz[Order + 1][16];
    for (int f = 0; f <= Order; ++f)
        for (int q = 0; q < 16; ++q)
            tz[f][q] = c[q] * bz[f][0] + c[16 + q] * bz[f][1] + c[32 + q] * bz[f][2] + c[48 + q] * bz[f][3];
    T ty[Order + 1][Order + 1][4]; // [f][e][i]
    for (int f = 0; f <= Order; ++f)
        for (int e = 0; e + f <= Order; ++e)
            for (int i = 0; i < 4; ++i)
                ty[f][e][i] = tz[f][i] * by[e][0] + tz[f][4 + i] * by[e][1] + tz[f][8 + i] * by[e][2] +
                              tz[f][12 + i] * by[e][3];
    auto x = [&](int d, int e, int f) {
        const T* r = ty[f][e];
        return r[0] * bx[d][0] + r[1] * bx[d][1] + r[2] * bx[d][2] + r[3] * bx[d][3];
    };
    out[0] = x(0, 0, 0);
    if (Order >= 1) {
        out[1] = x(1, 0, 0);
        out[2] = x(0, 1, 0);
        out[3] = x(0, 0, 1);
    }
    if (Order >= 2) {
        out[4] = x(2, 0, 0);
        out[5] = x(0, 2, 0);
        out[6] = x(0, 0, 2);
        out[7] = x(1, 1, 0);
        out[8] = x(1, 0, 1);
        out[9] = x(0, 1, 1);
    }
}

template <int Order, typename T>
void evalElement(const T* coeffs, int channels, bool rational, const Basis<T>& B, const double inv[3],
                 EvalResult& out)
{
    // Local-parameter derivatives -> index-space derivatives.
    auto widen = [&](const T* r, double* o) {
        o[0] = double(r[0]);
        if (Order >= 1) {
            o[1] = double(r[1]) * inv[0];
            o[2] = double(r[2]) * inv[1];
            o[3] = double(r[3]) * inv[2];
        }
        if (Order >= 2) {
            o[4] = double(r[4]) * inv[0] * inv[0];
            o[5] = double(r[5]) * inv[1] * inv[1];
            o[6] = double(r[6]) * inv[2] * inv[2];
            o[7] = double(r[7]) * inv[0] * inv[1];
            o[8] = double(r[8]) * inv[0] * inv[2];
            o[9] = double(r[9]) * inv[1] * inv[2];
        }
    };
    double w[10] = {1, 0, 0, 0, 0, 0, 0, 0, 0, 0};
    if (rational) {
        T wr[10];
        contract<Order>(coeffs + 64 * channels, B, wr);
        widen(wr, w);
    }
    for (int c = 0; c < channels; ++c) {
        T rr[10];
        double r[10];
        contract<Order>(coeffs + 64 * c, B, rr);
        widen(rr, r);
        storeQuotient<Order>(r, rational ? w : nullptr, c, out);
    }
}

template <int Order, typename T> void basisAt(const double s[3], Basis<T>& B)
{
    for (int a = 0; a < 3; ++a)
        math::bernstein3<T>(s[a], B.b[a][0], Order >= 1 ? B.b[a][1] : nullptr, Order >= 2 ? B.b[a][2] : nullptr);
}

} // namespace

void BezierField::Buffer::allocate(size_t n, bool zero)
{
    // No transparent-huge-page advice: on a machine whose free memory is fragmented, huge
    // page faults stall on compaction (faulting in gigabytes took several times longer and
    // varied widely with the advice), and the render phase was not faster with it.
    const size_t rounded = (std::max<size_t>(n, 1) + 63) / 64 * 64;
    void* p = std::aligned_alloc(64, rounded);
    if (!p) throw std::bad_alloc();
    if (zero) std::memset(p, 0, rounded);
    data.reset(static_cast<uint8_t*>(p), [](uint8_t* q) { std::free(q); });
    bytes = rounded;
}

void BezierField::build(const lattice::TLattice& lat, const double* control, int channels,
                        bool doublePrecision, bool threaded)
{
    if (!lat.hasElementAnchors())
        throw std::invalid_argument("BezierField::build: the lattice must be built with element anchors");
    mLazy.reset();
    setHeader(lat, channels, doublePrecision, /*elements=*/true);
    const size_t ncell = lat.cellCount();
    const size_t tsize = mDouble ? sizeof(double) : sizeof(float);

    const KnotIds ids = knotIds(lat, threaded);

    // One extraction pass into a staging buffer laid out as if every cell were rational;
    // then the exact layout (denominators only where the basis does not sum to one) is
    // copied out. Extraction dominates model loading, so it runs once, not twice.
    const std::vector<uint64_t> stageOffset = rationalLayout(lat);
    Buffer stage;
    stage.allocate(size_t(std::max<uint64_t>(stageOffset[ncell], 64)), /*zero=*/false); // fully written
    std::vector<uint8_t> rational(ncell, 0);
    tbb::enumerable_thread_specific<ExtractScratch> scratch([&ids] { return ExtractScratch(ids); });
    auto extractRange = [&](size_t b, size_t e) {
        std::vector<double> tmp;
        ExtractScratch& sc = scratch.local();
        const size_t bs = blockSize(true);
        for (size_t c = b; c < e; ++c) {
            const lattice::CellElements& ce = lat.cellElements(c);
            const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
            rational[c] = extractCell(lat, c, control, channels, ids, sc, tmp) ? 1 : 0;
            uint8_t* blk = stage.data.get() + stageOffset[c];
            if (mDouble) storeElements<double>(tmp, n, channels, bs, bs, blk);
            else storeElements<float>(tmp, n, channels, bs, bs, blk);
        }
    };
    util::forRange(ncell, threaded, 128, extractRange);

    // Cell records; coefficient blocks start on cache lines.
    mCells.assign(ncell, CellRecord());
    uint64_t lines = 0;
    mRationalElements = 0;
    for (size_t c = 0; c < ncell; ++c) {
        const lattice::CellElements& ce = lat.cellElements(c);
        CellRecord& rec = mCells[c];
        for (int a = 0; a < 3; ++a) rec.count[a] = ce.count[a];
        rec.rational = rational[c];
        rec.firstBreak = ce.firstBreak;
        rec.offset = lines * 64;
        const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
        lines += (n * blockSize(rec.rational) * tsize + 63) / 64;
        if (rational[c]) mRationalElements += n;
    }
    if (lines >= (uint64_t(1) << 32)) throw std::length_error("Bezier coefficients exceed 256 GB");
    // Compact the staging buffer in place, front to back: a cell's final offset never exceeds
    // its staging offset and a final block is never longer than a staging one, so a move only
    // overwrites data already moved. No second buffer is allocated and faulted in.
    uint8_t* base = stage.data.get();
    for (size_t c = 0; c < ncell; ++c) {
        const lattice::CellElements& ce = lat.cellElements(c);
        const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
        const uint8_t* src = base + stageOffset[c];
        uint8_t* dst = base + mCells[c].offset;
        const size_t want = blockSize(rational[c] != 0) * tsize, have = blockSize(true) * tsize;
        if (dst != src || want != have)
            for (size_t k = 0; k < n; ++k) std::memmove(dst + k * want, src + k * have, want);
        const uint64_t end = c + 1 < ncell ? mCells[c + 1].offset : lines * 64;
        std::memset(dst + n * want, 0, size_t(end - mCells[c].offset - n * want)); // padding
    }
    mBlocks = stage;
    mBlocks.bytes = size_t(lines) * 64;
#ifdef MADV_DONTNEED
    {
        // Give the unused tail's pages back (the allocation itself is freed as a whole later).
        const uintptr_t page = 4096;
        const uintptr_t from = (reinterpret_cast<uintptr_t>(base) + mBlocks.bytes + page - 1) / page * page;
        const uintptr_t to = (reinterpret_cast<uintptr_t>(base) + stage.bytes) / page * page; // whole pages of ours only
        if (to > from + (uintptr_t(2) << 20)) ::madvise(reinterpret_cast<void*>(from), size_t(to - from), MADV_DONTNEED);
    }
#endif

    buildTree(lat, /*lazy=*/false);
}

void BezierField::setHeader(const lattice::TLattice& lat, int channels, bool doublePrecision, bool elements)
{
    mChannels = channels;
    mDouble = doublePrecision;
    mOrigin = lat.origin();
    mRootSize = lat.rootSize();
    mRootCounts = lat.rootCounts();
    mBreaks = elements ? lat.breakpoints() : std::vector<int32_t>();
    mElementCount = elements ? lat.elementCount() : 0;
}

std::vector<uint64_t> BezierField::rationalLayout(const lattice::TLattice& lat) const
{
    const size_t ncell = lat.cellCount();
    const size_t tsize = mDouble ? sizeof(double) : sizeof(float);
    std::vector<uint64_t> offset(ncell + 1, 0);
    for (size_t c = 0; c < ncell; ++c) {
        const lattice::CellElements& ce = lat.cellElements(c);
        const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
        offset[c + 1] = offset[c] + (n * blockSize(true) * tsize + 63) / 64 * 64;
    }
    return offset;
}

void BezierField::buildTree(const lattice::TLattice& lat, bool lazy)
{
    const auto& nodes = lat.nodes();
    mTree.resize(nodes.size());
    for (size_t n = 0; n < nodes.size(); ++n) {
        TreeEntry& t = mTree[n];
        if (!nodes[n].isLeaf()) {
            t = {nodes[n].firstChild, 0};
            continue;
        }
        if (lazy) { // every cell is cut and extracted on first use
            t = {kLeafLazy, uint32_t(nodes[n].leaf)};
            continue;
        }
        const CellRecord& rec = mCells[size_t(nodes[n].leaf)];
        if (rec.count[0] != 1 || rec.count[1] != 1 || rec.count[2] != 1)
            t = {kLeafMulti, uint32_t(nodes[n].leaf)};
        else
            t = {rec.rational ? kLeafSingleRational : kLeafSingle, uint32_t(rec.offset / 64)};
    }
}

/// Lazy extraction's storage: offsets into slots of 64 MB, each slot's memory allocated when
/// first needed (a block larger than a slot gets consecutive slots of one allocation), so that
/// nothing is sized before the cells are cut into elements. at(offset) is the address.
struct BezierField::Arena {
    static constexpr int kShift = 26;
    static constexpr uint64_t kSlot = uint64_t(1) << kShift;
    static constexpr size_t kSlots = 4096; // 256 GB: line offsets fit 32 bits
    std::unique_ptr<uint8_t*[]> slot{new uint8_t*[kSlots]()};
    std::vector<std::unique_ptr<uint8_t, void (*)(void*)>> blocks;
    std::mutex lock;
    uint64_t used = 0; // next free offset (under the lock)
    std::atomic<uint64_t> bytes{0}; // handed out

    uint8_t* at(uint64_t offset) const { return slot[offset >> kShift] + (offset & (kSlot - 1)); }
    /// A 64-byte aligned block of @a n bytes (contents undefined); returns its offset.
    uint64_t allocate(size_t n)
    {
        n = (std::max<size_t>(n, 1) + 63) / 64 * 64;
        std::lock_guard<std::mutex> g(lock);
        uint64_t o = used;
        const uint64_t inSlot = o & (kSlot - 1);
        if (inSlot != 0 && inSlot + n > kSlot) o = (o | (kSlot - 1)) + 1; // next slot
        const size_t s0 = size_t(o >> kShift), s1 = size_t((o + n - 1) >> kShift);
        if (s1 >= kSlots) throw std::length_error("Bezier coefficients exceed 256 GB");
        if (!slot[s0] || s1 > s0) { // a fresh slot (or run of slots): starts on a slot boundary
            const size_t k = s1 - s0 + 1;
            void* p = std::aligned_alloc(64, size_t(k * kSlot));
            if (!p) throw std::bad_alloc();
            blocks.emplace_back(static_cast<uint8_t*>(p), std::free);
            for (size_t j = 0; j < k; ++j) slot[s0 + j] = static_cast<uint8_t*>(p) + j * kSlot;
        }
        used = o + n;
        bytes.fetch_add(n, std::memory_order_relaxed);
        return o;
    }
    /// The same from a thread's own range [next, end), refilled 1 MB at a time (blocks over
    /// 256 KB come from the arena directly): no lock for most blocks.
    uint64_t allocate(size_t n, uint64_t& next, uint64_t& end)
    {
        constexpr size_t kRange = size_t(1) << 20;
        n = (std::max<size_t>(n, 1) + 63) / 64 * 64;
        if (next + n <= end) {
            const uint64_t o = next;
            next += n;
            return o;
        }
        if (n > kRange / 4) return allocate(n);
        const uint64_t o = allocate(kRange);
        next = o + n;
        end = o + kRange;
        return o;
    }
};

struct BezierField::LazyState {
    enum : uint8_t { kPending = 0, kBusy = 1, kReady = 2, kReadyRational = 3 };
    std::shared_ptr<const lattice::TLattice> lattice;
    std::vector<double> control;
    KnotIds ids;
    /// Per cell: kPending until it is cut into elements and its storage exists (kBusy while
    /// one thread does that), then kReady; its record is written before.
    std::unique_ptr<std::atomic<uint8_t>[]> cellState;
    std::unique_ptr<CellRecord[]> cells;
    /// Breakpoints of the cells cut so far (room for the most a cell can have, edge - 1 per axis).
    std::unique_ptr<int32_t[]> breaks;
    std::atomic<uint64_t> breaksUsed{0};
    /// Per cell of several elements: per element the arena offset of its coefficients (given
    /// storage of its own size when it is first extracted, so that a cell a ray crosses at one
    /// corner does not hold room for all its elements), then one state byte per element
    /// (kPending, kBusy, kReady, kReadyRational).
    Arena arena;
    /// That layout, for a cell of @a n elements whose storage starts at @a base.
    static size_t multiBytes(size_t n) { return n * sizeof(uint64_t) + n; }
    static uint64_t* elementOffsets(uint8_t* base) { return reinterpret_cast<uint64_t*>(base); }
    static std::atomic<uint8_t>* elementStates(uint8_t* base, size_t n)
    {
        return reinterpret_cast<std::atomic<uint8_t>*>(base + n * sizeof(uint64_t));
    }
    tbb::enumerable_thread_specific<ExtractScratch> scratch;
    tbb::enumerable_thread_specific<std::vector<double>> tmp;
    std::atomic<size_t> elements{0}, rationalElements{0}, cellsCut{0}, elementsCut{0};
    LazyState() : scratch([this] { return ExtractScratch(ids); }) {}

    /// Extract the element of box @a eb, anchors [first, last), into this thread's tmp
    /// (numerators, then the denominator); @return whether it is rational.
    bool extract(const lattice::IntBox& eb, const uint32_t* first, const uint32_t* last, int channels,
                 ExtractScratch& sc)
    {
        std::vector<double>& t = tmp.local();
        t.resize(size_t(channels + 1) * 64);
        extractElement(eb, first, last, control.data(), channels, ids, sc, t.data() + 64 * channels, t.data());
        return !isUnity(t.data() + 64 * channels);
    }
    /// Store what extract() left in this thread's tmp at @a dst, as @a bs coefficients in
    /// double or float, and count it.
    void store(int channels, size_t bs, bool doublePrecision, bool rational, uint8_t* dst)
    {
        const std::vector<double>& t = tmp.local();
        if (doublePrecision) storeElements<double>(t, 1, channels, bs, bs, dst);
        else storeElements<float>(t, 1, channels, bs, bs, dst);
        elements.fetch_add(1, std::memory_order_relaxed);
        if (rational) rationalElements.fetch_add(1, std::memory_order_relaxed);
    }
};

void BezierField::buildLazy(std::shared_ptr<const lattice::TLattice> latPtr, const double* control, int channels,
                            bool doublePrecision)
{
    const lattice::TLattice& lat = *latPtr;
    auto lz = std::make_shared<LazyState>();
    lz->lattice = std::move(latPtr);
    lz->control.assign(control, control + lat.anchorCount() * size_t(channels));
    lz->ids = knotIds(lat, true);
    setHeader(lat, channels, doublePrecision, /*elements=*/false); // they come per cell
    mCells.clear();
    mRationalElements = 0;
    mBlocks = Buffer();
    const size_t ncell = lat.cellCount();
    lz->cellState.reset(new std::atomic<uint8_t>[ncell]);
    for (size_t c = 0; c < ncell; ++c) lz->cellState[c].store(LazyState::kPending, std::memory_order_relaxed);
    lz->cells.reset(new CellRecord[ncell]);
    uint64_t maxBreaks = 0;
    for (size_t c = 0; c < ncell; ++c) maxBreaks += 3 * uint64_t(lat.cellBox(c).extent()[0] - 1);
    if (maxBreaks >= (uint64_t(1) << 32)) throw std::length_error("lattice has too many cells for lazy extraction");
    lz->breaks.reset(new int32_t[std::max<uint64_t>(maxBreaks, 1)]); // written per cell when cut
    mLazy = std::move(lz);
    buildTree(lat, /*lazy=*/true);
}

BezierField::TreeEntry BezierField::ensureCell(size_t cell) const
{
    LazyState& lz = *mLazy;
    std::atomic<uint8_t>& st = lz.cellState[cell];
    auto entry = [&]() -> TreeEntry {
        const CellRecord& rec = lz.cells[cell];
        if (rec.count[0] == 1 && rec.count[1] == 1 && rec.count[2] == 1)
            return {rec.rational ? kLeafSingleRational : kLeafSingle, uint32_t(rec.offset / 64)};
        return {kLeafMulti, uint32_t(cell)};
    };
    uint8_t s = st.load(std::memory_order_acquire);
    if (s == LazyState::kReady) return entry();
    uint8_t expected = LazyState::kPending;
    if (s == LazyState::kPending &&
        st.compare_exchange_strong(expected, LazyState::kBusy, std::memory_order_acquire)) {
        try {
            const lattice::TLattice& lat = *lz.lattice;
            ExtractScratch& sc = lz.scratch.local();
            const lattice::IntBox cb = lat.cellBox(cell);
            // The cell's anchors, and its cuts from their knot vectors by id (the small tables,
            // not the anchors).
            const uint32_t *first = nullptr, *last = nullptr;
            if (lat.hasElementAnchors()) {
                lat.cellCuts(cell, sc.cuts);
            } else {
                std::tie(first, last) = lat.cellElementAnchors(cell, cb, true, sc.anchors);
                const KnotIds& ids = lz.ids;
                lattice::TLattice::cutCell(cb, size_t(last - first), [&](size_t i, int ax) -> const lattice::IntKnots& {
                    return ids.knots[ax][ids.id[size_t(first[i]) * 3 + size_t(ax)]];
                }, sc.cuts);
            }
            CellRecord rec;
            size_t nb = 0;
            for (int a = 0; a < 3; ++a) {
                if (sc.cuts[size_t(a)].size() - 1 > 255)
                    throw ValueError("cell " + std::to_string(cell) + " has more than 255 elements per axis");
                rec.count[a] = uint8_t(sc.cuts[size_t(a)].size() - 1);
                nb += sc.cuts[size_t(a)].size() - 2;
            }
            const size_t n = size_t(rec.count[0]) * rec.count[1] * rec.count[2];
            const size_t tsize = mDouble ? 8 : 4;
            if (n == 1) { // extract it now: it is about to be evaluated
                if (lat.hasElementAnchors()) {
                    const uint32_t e = lat.cellElements(cell).firstElement;
                    first = lat.elementAnchorsBegin(e);
                    last = lat.elementAnchorsEnd(e);
                }
                const bool rat = lz.extract(cb, first, last, mChannels, sc);
                const size_t bs = blockSize(rat);
                rec.rational = rat ? 1 : 0;
                rec.offset = lz.arena.allocate(bs * tsize, sc.arenaNext, sc.arenaEnd);
                lz.store(mChannels, bs, mDouble, rat, lz.arena.at(rec.offset));
            } else { // per element an arena offset (its storage comes when it is extracted), and its state
                rec.offset = lz.arena.allocate(LazyState::multiBytes(n), sc.arenaNext, sc.arenaEnd);
                std::atomic<uint8_t>* states = LazyState::elementStates(lz.arena.at(rec.offset), n);
                for (size_t k = 0; k < n; ++k)
                    new (states + k) std::atomic<uint8_t>(LazyState::kPending);
                rec.firstBreak = uint32_t(lz.breaksUsed.fetch_add(nb, std::memory_order_relaxed));
                int32_t* br = lz.breaks.get() + rec.firstBreak;
                for (int a = 0; a < 3; ++a)
                    for (size_t i = 1; i + 1 < sc.cuts[size_t(a)].size(); ++i) *br++ = sc.cuts[size_t(a)][i];
            }
            lz.cells[cell] = rec;
            lz.cellsCut.fetch_add(1, std::memory_order_relaxed);
            lz.elementsCut.fetch_add(n, std::memory_order_relaxed);
        } catch (...) {
            st.store(LazyState::kPending, std::memory_order_release); // others may retry
            throw;
        }
        st.store(LazyState::kReady, std::memory_order_release);
        return entry();
    }
    // Another thread cuts this cell (microseconds): wait for it.
    while ((s = st.load(std::memory_order_acquire)) != LazyState::kReady) {
        if (s == LazyState::kPending) return ensureCell(cell); // it failed: try ourselves
        std::this_thread::yield();
    }
    return entry();
}

bool BezierField::ensureElement(size_t cell, size_t local, const int32_t lo[3], const int32_t hi[3]) const
{
    LazyState& lz = *mLazy;
    const CellRecord& rec = lz.cells[cell];
    const size_t n = size_t(rec.count[0]) * rec.count[1] * rec.count[2];
    const size_t tsize = mDouble ? 8 : 4;
    uint8_t* base = lz.arena.at(rec.offset);
    std::atomic<uint8_t>& st = LazyState::elementStates(base, n)[local];
    uint8_t s = st.load(std::memory_order_acquire);
    if (s >= LazyState::kReady) return s == LazyState::kReadyRational;
    uint8_t expected = LazyState::kPending;
    if (s == LazyState::kPending &&
        st.compare_exchange_strong(expected, LazyState::kBusy, std::memory_order_acquire)) {
        bool rat = false;
        try {
            const lattice::TLattice& lat = *lz.lattice;
            ExtractScratch& sc = lz.scratch.local();
            const lattice::IntBox eb{lattice::Coord(lo[0], lo[1], lo[2]), lattice::Coord(hi[0], hi[1], hi[2])};
            const uint32_t *first, *last;
            if (lat.hasElementAnchors()) {
                const size_t e = lat.cellElements(cell).firstElement + local;
                first = lat.elementAnchorsBegin(e);
                last = lat.elementAnchorsEnd(e);
            } else {
                std::tie(first, last) = lat.cellElementAnchors(cell, eb, false, sc.anchors);
            }
            rat = lz.extract(eb, first, last, mChannels, sc);
            // Its own storage, of its own size; the offset is published by the state's release.
            const size_t bs = blockSize(rat);
            const uint64_t at = lz.arena.allocate(bs * tsize, sc.arenaNext, sc.arenaEnd);
            lz.store(mChannels, bs, mDouble, rat, lz.arena.at(at));
            LazyState::elementOffsets(base)[local] = at;
        } catch (...) {
            st.store(LazyState::kPending, std::memory_order_release); // others may retry
            throw;
        }
        st.store(rat ? LazyState::kReadyRational : LazyState::kReady, std::memory_order_release);
        return rat;
    }
    // Another thread extracts this element (about a microsecond): wait for it.
    while ((s = st.load(std::memory_order_acquire)) < LazyState::kReady) {
        if (s == LazyState::kPending) return ensureElement(cell, local, lo, hi); // it failed: try ourselves
        std::this_thread::yield();
    }
    return s == LazyState::kReadyRational;
}

struct BezierField::Streamer::Impl {
    const BezierField& field;
    const lattice::TLattice* lat = nullptr; // null: an eager field (evaluated directly)
    std::unique_ptr<ExtractScratch> sc;
    lattice::TLattice::RootCellLists lists;
    bool haveLists = false;
    std::array<std::vector<int32_t>, 3> cuts;
    std::vector<uint32_t> anchorScratch;
    int64_t cell = -1;
    std::vector<uint8_t> state; // per element of the cell: 0 pending, 1 polynomial, 2 rational
    std::vector<uint8_t> coeffs; // per element of the cell, at the rational stride
    std::vector<double> tmp;
    std::vector<std::pair<int32_t, uint32_t>> order;
    std::vector<EvalResult> direct;

    bool directMode = false;
    std::vector<std::array<uint16_t, 3>> directPiece; // per anchor of the direct cell: piece per axis
    const uint32_t* directFirst = nullptr;
    const uint32_t* directLast = nullptr;
    lattice::IntBox directBox;
    std::vector<double> directVal[3];                  // per distinct piece: value at the point

    explicit Impl(const BezierField& f, bool d) : field(f), directMode(d)
    {
        if (!f.mLazy) return;
        lat = f.mLazy->lattice.get();
        sc = std::make_unique<ExtractScratch>(f.mLazy->ids);
    }
    /// Cut cell @a c into elements (none extracted yet), as the lazy field cuts it.
    void setCell(int32_t c)
    {
        cell = c;
        if (lat->hasElementAnchors()) {
            lat->cellCuts(size_t(c), cuts);
        } else {
            const size_t root = size_t(lat->rootOfCell(size_t(c)));
            if (!haveLists || lists.root != root) {
                lat->makeRootCellLists(root, lists);
                haveLists = true;
            }
            lat->cellCuts(size_t(c), lists, cuts);
        }
        const size_t n = (cuts[0].size() - 1) * (cuts[1].size() - 1) * (cuts[2].size() - 1);
        state.assign(n, 0);
        const size_t stride = field.blockSize(true) * (field.mDouble ? 8 : 4);
        if (coeffs.size() < n * stride) coeffs.resize(n * stride);
    }
    /// The element @a local (box @a eb) of the current cell, extracted as ensureCell or
    /// ensureElement would; @return whether it is rational.
    bool extract(size_t local, const lattice::IntBox& eb)
    {
        const int ch = field.mChannels;
        const bool single = state.size() == 1;
        const uint32_t *first, *last;
        if (lat->hasElementAnchors()) {
            const size_t e = lat->cellElements(size_t(cell)).firstElement + local;
            first = lat->elementAnchorsBegin(e);
            last = lat->elementAnchorsEnd(e);
        } else {
            std::tie(first, last) = lat->cellElementAnchors(size_t(cell), eb, single, lists, anchorScratch);
        }
        tmp.resize(size_t(ch + 1) * 64);
        extractElement(eb, first, last, field.mLazy->control.data(), ch, field.mLazy->ids, *sc, tmp.data() + 64 * ch,
                       tmp.data());
        const bool rat = !isUnity(tmp.data() + 64 * ch);
        const size_t bs = field.blockSize(rat), tsize = field.mDouble ? 8 : 4;
        uint8_t* dst = coeffs.data() + local * field.blockSize(true) * tsize;
        if (field.mDouble) storeElements<double>(tmp, 1, ch, bs, bs, dst);
        else storeElements<float>(tmp, 1, ch, bs, bs, dst);
        state[local] = rat ? 2 : 1;
        return rat;
    }
    /// Prepare the direct evaluation of the current cell, which is one element: its anchors
    /// and their distinct 1-D pieces over the cell.
    void prepareDirect()
    {
        directBox = lat->cellBox(size_t(cell));
        if (lat->hasElementAnchors()) {
            const size_t e = lat->cellElements(size_t(cell)).firstElement;
            directFirst = lat->elementAnchorsBegin(e);
            directLast = lat->elementAnchorsEnd(e);
        } else {
            std::tie(directFirst, directLast) = lat->cellElementAnchors(size_t(cell), directBox, true, lists, anchorScratch);
        }
        ExtractScratch& x = *sc;
        const KnotIds& ids = field.mLazy->ids;
        for (int ax = 0; ax < 3; ++ax) x.piece[ax].clear();
        const uint64_t stamp = ++x.calls << 16;
        directPiece.resize(size_t(directLast - directFirst));
        size_t k = 0;
        for (const uint32_t* it = directFirst; it != directLast; ++it, ++k) {
            const uint32_t* idp = ids.id.data() + size_t(*it) * 3;
            for (int ax = 0; ax < 3; ++ax) {
                bool added;
                directPiece[k][size_t(ax)] =
                    pieceIndex(x, ids, ax, idp[ax], directBox.lo[ax], directBox.hi[ax], stamp, added);
            }
        }
    }
    /// The value at @a p of the cell prepared by prepareDirect: sum_a c_a B_a(p) / sum_a B_a(p).
    void evalDirect(const Vec3d& p, double* out)
    {
        const ExtractScratch& x = *sc;
        for (int ax = 0; ax < 3; ++ax) {
            const double w = double(directBox.hi[ax] - directBox.lo[ax]);
            double bb[4];
            math::bernstein3((p[ax] - directBox.lo[ax]) / w, bb, nullptr, nullptr);
            std::vector<double>& v = directVal[ax];
            v.resize(x.piece[ax].size());
            for (size_t u = 0; u < v.size(); ++u) {
                const std::array<double, 4>& c = x.piece[ax][u];
                v[u] = c[0] * bb[0] + c[1] * bb[1] + c[2] * bb[2] + c[3] * bb[3];
            }
        }
        const int ch = field.mChannels;
        const double* control = field.mLazy->control.data();
        double num[3] = {0.0, 0.0, 0.0}, den = 0.0;
        size_t k = 0;
        for (const uint32_t* it = directFirst; it != directLast; ++it, ++k) {
            const std::array<uint16_t, 3>& u = directPiece[k];
            const double b = directVal[0][u[0]] * directVal[1][u[1]] * directVal[2][u[2]];
            den += b;
            for (int c = 0; c < ch; ++c) num[c] += b * control[size_t(*it) * size_t(ch) + size_t(c)];
        }
        for (int c = 0; c < ch; ++c) out[c] = num[c] / den;
    }
    template <typename T> void evalInCell(const Vec3d& p, double* out)
    {
        int idx[3];
        lattice::IntBox eb;
        double sl[3], inv[3];
        for (int a = 0; a < 3; ++a) {
            const std::vector<int32_t>& c = cuts[size_t(a)];
            const int nb = int(c.size()) - 2;
            int i = 0;
            while (i < nb && p[a] >= c[size_t(i) + 1]) ++i;
            idx[a] = i;
            eb.lo[a] = c[size_t(i)];
            eb.hi[a] = c[size_t(i) + 1];
            inv[a] = 1.0 / double(eb.hi[a] - eb.lo[a]); // as locate (exact for a power of two)
            sl[a] = (p[a] - eb.lo[a]) * inv[a];
        }
        const size_t local = size_t((idx[2] * int(cuts[1].size() - 1) + idx[1]) * int(cuts[0].size() - 1) + idx[0]);
        const bool rat = state[local] ? state[local] == 2 : extract(local, eb);
        const T* co = reinterpret_cast<const T*>(coeffs.data() + local * field.blockSize(true) * sizeof(T));
        Basis<T> B;
        basisAt<0>(sl, B);
        EvalResult r;
        evalElement<0, T>(co, field.mChannels, rat, B, inv, r);
        for (int c = 0; c < field.mChannels; ++c) out[c] = r.value[c];
    }
};

BezierField::Streamer::Streamer(const BezierField& field, bool direct) : mImpl(std::make_unique<Impl>(field, direct)) {}
BezierField::Streamer::~Streamer() = default;

void BezierField::Streamer::values(const Vec3d* p, size_t n, double* values, uint8_t* inside)
{
    Impl& m = *mImpl;
    const int ch = m.field.mChannels;
    if (!m.lat) {
        m.direct.resize(n);
        m.field.evalBatch(p, n, 0, m.direct.data(), inside);
        for (size_t i = 0; i < n; ++i)
            if (inside[i])
                for (int c = 0; c < ch; ++c) values[i * size_t(ch) + size_t(c)] = m.direct[i].value[c];
        return;
    }
    m.order.resize(n);
    for (size_t i = 0; i < n; ++i) m.order[i] = {m.lat->cellAt(p[i]), uint32_t(i)};
    std::sort(m.order.begin(), m.order.end());
    bool directCell = false;
    for (size_t k = 0; k < n; ++k) {
        const auto [c, i] = m.order[k];
        inside[i] = c >= 0;
        if (c < 0) continue;
        if (c != m.cell) {
            m.setCell(c);
            // The cell's points are a run of the sorted order.
            size_t run = 1;
            while (k + run < n && m.order[k + run].first == c) ++run;
            directCell = m.directMode && m.state.size() == 1 && run <= kDirectPoints;
            if (directCell) m.prepareDirect();
        }
        if (directCell) m.evalDirect(p[i], values + size_t(i) * size_t(ch));
        else if (m.field.mDouble) m.evalInCell<double>(p[i], values + size_t(i) * size_t(ch));
        else m.evalInCell<float>(p[i], values + size_t(i) * size_t(ch));
    }
}

size_t BezierField::rationalElementCount() const
{
    return mLazy ? mLazy->rationalElements.load(std::memory_order_relaxed) : mRationalElements;
}

size_t BezierField::extractedElementCount() const
{
    return mLazy ? mLazy->elements.load(std::memory_order_relaxed) : mElementCount;
}

size_t BezierField::elementCount() const
{
    return mLazy ? mLazy->elementsCut.load(std::memory_order_relaxed) : mElementCount;
}

size_t BezierField::cellCount() const
{
    return mLazy ? mLazy->lattice->cellCount() : mCells.size();
}

size_t BezierField::cutCellCount() const
{
    return mLazy ? mLazy->cellsCut.load(std::memory_order_relaxed) : mCells.size();
}

bool BezierField::valueBounds(const Vec3d& lo, const Vec3d& hi, double* vmin, double* vmax) const
{
    if (mTree.empty()) return false;
    double blo[3], bhi[3];
    int32_t r0[3], r1[3];
    for (int a = 0; a < 3; ++a) {
        const double extent = double(mRootCounts[a]) * mRootSize;
        blo[a] = std::max(lo[a] - mOrigin[a], 0.0);
        bhi[a] = std::min(hi[a] - mOrigin[a], extent);
        if (!(blo[a] <= bhi[a])) return false;
        r0[a] = std::min<int32_t>(int32_t(blo[a] / mRootSize), mRootCounts[a] - 1);
        r1[a] = std::min<int32_t>(int32_t(bhi[a] / mRootSize), mRootCounts[a] - 1);
    }
    double mn[kMaxChannels], mx[kMaxChannels];
    for (int c = 0; c < mChannels; ++c) {
        mn[c] = std::numeric_limits<double>::infinity();
        mx[c] = -mn[c];
    }
    auto coeffAt = [this](const uint8_t* block, size_t q) {
        return mDouble ? reinterpret_cast<const double*>(block)[q]
                       : double(reinterpret_cast<const float*>(block)[q]);
    };
    auto elementRange = [&](const uint8_t* block, bool rational) {
        for (int q = 0; q < 64; ++q) {
            const double w = rational ? coeffAt(block, size_t(mChannels) * 64 + size_t(q)) : 1.0;
            for (int c = 0; c < mChannels; ++c) {
                const double v = coeffAt(block, size_t(c) * 64 + size_t(q)) / w;
                mn[c] = std::min(mn[c], v);
                mx[c] = std::max(mx[c], v);
            }
        }
    };
    auto anchorRange = [&](const uint32_t* first, const uint32_t* last) {
        for (const uint32_t* a = first; a != last; ++a)
            for (int c = 0; c < mChannels; ++c) {
                const double v = mLazy->control[size_t(*a) * size_t(mChannels) + size_t(c)];
                mn[c] = std::min(mn[c], v);
                mx[c] = std::max(mx[c], v);
            }
    };
    // Lazy without element anchors: the box around the cells the box touches (relative).
    int32_t cellsLo[3] = {INT32_MAX, INT32_MAX, INT32_MAX}, cellsHi[3] = {INT32_MIN, INT32_MIN, INT32_MIN};
    const size_t tsize = mDouble ? 8 : 4;
    // Walk the octree depth first through the nodes that overlap the box (relative coords).
    struct Item { int32_t node; int32_t lo[3]; int32_t size; };
    std::vector<Item> stack;
    for (int32_t z = r0[2]; z <= r1[2]; ++z)
        for (int32_t y = r0[1]; y <= r1[1]; ++y)
            for (int32_t x = r0[0]; x <= r1[0]; ++x)
                stack.push_back({(z * mRootCounts[1] + y) * mRootCounts[0] + x,
                                 {x * mRootSize, y * mRootSize, z * mRootSize}, mRootSize});
    while (!stack.empty()) {
        const Item it = stack.back();
        stack.pop_back();
        const TreeEntry t = entryAt(size_t(it.node));
        if (t.child >= 0) {
            const int32_t h = it.size / 2;
            for (int c = 0; c < 8; ++c) {
                Item ch{t.child + c, {it.lo[0], it.lo[1], it.lo[2]}, h};
                bool overlap = true;
                for (int a = 0; a < 3; ++a) {
                    if (c & (1 << a)) ch.lo[a] += h;
                    overlap = overlap && double(ch.lo[a]) <= bhi[a] && double(ch.lo[a] + h) >= blo[a];
                }
                if (overlap) stack.push_back(ch);
            }
        } else if (mLazy) {
            // The field is a convex combination of the control values of the anchors whose
            // support meets the cell (those of its elements).
            const lattice::TLattice& lat = *mLazy->lattice;
            if (lat.hasElementAnchors()) {
                const size_t cell = size_t(lat.nodes()[size_t(it.node)].leaf);
                const lattice::CellElements& ce = lat.cellElements(cell);
                const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
                for (size_t e = ce.firstElement; e < ce.firstElement + n; ++e)
                    anchorRange(lat.elementAnchorsBegin(e), lat.elementAnchorsEnd(e));
            } else { // below, from the roots' anchor lists
                for (int a = 0; a < 3; ++a) {
                    cellsLo[a] = std::min(cellsLo[a], it.lo[a]);
                    cellsHi[a] = std::max(cellsHi[a], it.lo[a] + it.size);
                }
            }
        } else if (t.child != kLeafMulti) {
            elementRange(mBlocks.data.get() + uint64_t(t.info) * 64, t.child == kLeafSingleRational);
        } else {
            const CellRecord& rec = mCells[t.info];
            const size_t n = size_t(rec.count[0]) * rec.count[1] * rec.count[2];
            const size_t bs = blockSize(rec.rational != 0) * tsize;
            for (size_t k = 0; k < n; ++k)
                elementRange(mBlocks.data.get() + rec.offset + k * bs, rec.rational != 0);
        }
    }
    if (cellsLo[0] <= cellsHi[0]) {
        // The anchors whose support meets the interior of the box around those cells (a
        // superset of those meeting the cells), from the lists of the roots it overlaps:
        // each root's anchors are contiguous, and no cell list is made.
        const lattice::TLattice& lat = *mLazy->lattice;
        const lattice::IntBox cells{mOrigin + lattice::Coord(cellsLo[0], cellsLo[1], cellsLo[2]),
                                    mOrigin + lattice::Coord(cellsHi[0], cellsHi[1], cellsHi[2])};
        lat.forEachRootMeeting(cells, [&](size_t r) {
            for (const uint32_t* a = lat.rootAnchorsBegin(r); a != lat.rootAnchorsEnd(r); ++a) {
                const lattice::IntBox& sb = lat.support(*a);
                bool meets = true;
                for (int ax = 0; ax < 3; ++ax) meets = meets && sb.lo[ax] < cells.hi[ax] && cells.lo[ax] < sb.hi[ax];
                if (meets) anchorRange(a, a + 1);
            }
        });
    }
    for (int c = 0; c < mChannels; ++c) {
        vmin[c] = mn[c];
        vmax[c] = mx[c];
    }
    return true;
}

size_t BezierField::memoryBytes() const
{
    const size_t tree = mTree.size() * sizeof(TreeEntry);
    if (mLazy) // the storage of the cells cut so far, and per cell a record and a state byte
        return mLazy->arena.bytes.load(std::memory_order_relaxed) + tree +
               mLazy->breaksUsed.load(std::memory_order_relaxed) * 4 +
               mLazy->lattice->cellCount() * (sizeof(CellRecord) + 1);
    return mBlocks.bytes + mCells.size() * sizeof(CellRecord) + tree + mBreaks.size() * 4;
}

bool BezierField::locate(const Vec3d& p, Location& loc, double* boxLo, double* boxHi) const
{
    int32_t lo[3], rc[3];
    // Root sizes and cell sizes are powers of two: their reciprocals, and the products with
    // them, are exact (no divisions on this path).
    const double invRoot = 1.0 / mRootSize;
    for (int a = 0; a < 3; ++a) {
        const double rel = p[a] - mOrigin[a];
        const double extent = double(mRootCounts[a]) * mRootSize;
        if (!(rel >= 0.0 && rel <= extent)) return false; // also rejects NaN
        rc[a] = std::min<int32_t>(int32_t(rel * invRoot), mRootCounts[a] - 1);
        lo[a] = mOrigin[a] + rc[a] * mRootSize;
    }
    int32_t n = (rc[2] * mRootCounts[1] + rc[1]) * mRootCounts[0] + rc[0];
    int32_t size = mRootSize;
    double invSize = invRoot;
    TreeEntry t;
    while ((t = entryAt(size_t(n))).child >= 0) {
        size >>= 1;
        invSize *= 2.0;
        int c = 0;
        for (int a = 0; a < 3; ++a)
            if (p[a] >= lo[a] + size) {
                c |= (1 << a);
                lo[a] += size;
            }
        n = t.child + c;
    }
    if (t.child == kLeafLazy) { // cut (and if it is one element, extract), then point the leaf there
        t = ensureCell(t.info);
        __atomic_store(&mTree[size_t(n)], &t, __ATOMIC_RELEASE);
    }
    if (t.child != kLeafMulti) {
        loc.rational = t.child == kLeafSingleRational;
        loc.coeffs = mLazy ? mLazy->arena.at(uint64_t(t.info) * 64) : mBlocks.data.get() + uint64_t(t.info) * 64;
        const double inv = invSize;
        for (int a = 0; a < 3; ++a) {
            loc.inv[a] = inv;
            loc.s[a] = (p[a] - lo[a]) * inv;
        }
        if (boxLo)
            for (int a = 0; a < 3; ++a) {
                boxLo[a] = lo[a];
                boxHi[a] = double(lo[a] + size);
            }
        return true;
    }
    const CellRecord& rec = mLazy ? mLazy->cells[t.info] : mCells[t.info];
    const int32_t* br = (mLazy ? mLazy->breaks.get() : mBreaks.data()) + rec.firstBreak;
    int idx[3];
    int32_t elo[3], ehi[3];
    for (int a = 0; a < 3; ++a) {
        const int nb = rec.count[a] - 1;
        int i = 0;
        while (i < nb && p[a] >= br[i]) ++i;
        const int32_t e0 = i > 0 ? br[i - 1] : lo[a];
        const int32_t e1 = i < nb ? br[i] : lo[a] + size;
        idx[a] = i;
        elo[a] = e0;
        ehi[a] = e1;
        loc.inv[a] = 1.0 / double(e1 - e0);
        loc.s[a] = (p[a] - e0) * loc.inv[a];
        if (boxLo) {
            boxLo[a] = e0;
            boxHi[a] = e1;
        }
        br += nb;
    }
    const size_t local = size_t((idx[2] * rec.count[1] + idx[1]) * rec.count[0] + idx[0]);
    if (mLazy) {
        loc.rational = ensureElement(t.info, local, elo, ehi);
        loc.coeffs = mLazy->arena.at(LazyState::elementOffsets(mLazy->arena.at(rec.offset))[local]);
        return true;
    }
    loc.rational = rec.rational != 0;
    loc.coeffs = mBlocks.data.get() + rec.offset + local * blockSize(loc.rational) * (mDouble ? 8 : 4);
    return true;
}

template <typename T> bool BezierField::evalT(const Vec3d& p, int order, EvalResult& out) const
{
    Location loc;
    if (!locate(p, loc)) return false;
    evalAt<T>(loc, order, out);
    return true;
}

template <typename T> void BezierField::evalAt(const Location& loc, int order, EvalResult& out) const
{
    const T* coeffs = reinterpret_cast<const T*>(loc.coeffs);
    const bool rational = loc.rational;
    Basis<T> B;
    switch (order) {
    case 0:
        basisAt<0>(loc.s, B);
        evalElement<0, T>(coeffs, mChannels, rational, B, loc.inv, out);
        break;
    case 1:
        basisAt<1>(loc.s, B);
        evalElement<1, T>(coeffs, mChannels, rational, B, loc.inv, out);
        break;
    default:
        basisAt<2>(loc.s, B);
        evalElement<2, T>(coeffs, mChannels, rational, B, loc.inv, out);
        break;
    }
}

template <typename T>
void BezierField::evalBatchT(const Vec3d* p, size_t n, int order, EvalResult* out, uint8_t* inside) const
{
    constexpr size_t kChunk = 16;
    Location loc[kChunk];
    for (size_t base = 0; base < n; base += kChunk) {
        const size_t m = std::min(kChunk, n - base);
        for (size_t i = 0; i < m; ++i) {
            inside[base + i] = locate(p[base + i], loc[i]) ? 1 : 0;
            if (!inside[base + i]) continue;
            const uint8_t* c = loc[i].coeffs;
            const size_t bytes = blockSize(loc[i].rational) * sizeof(T);
            for (size_t off = 0; off < bytes; off += 64) __builtin_prefetch(c + off);
        }
        for (size_t i = 0; i < m; ++i)
            if (inside[base + i]) evalAt<T>(loc[i], order, out[base + i]);
    }
}

bool BezierField::eval(const Vec3d& p, int order, EvalResult& out, Cursor& cur) const
{
    Location loc;
    // Inside the cached element's half-open box: the search would find the same element
    // (it sends points on a splitting plane or break to the upper side), and the local
    // parameters below are computed as it computes them.
    if (cur.coeffs && p[0] >= cur.lo[0] && p[0] < cur.hi[0] && p[1] >= cur.lo[1] && p[1] < cur.hi[1] &&
        p[2] >= cur.lo[2] && p[2] < cur.hi[2]) {
        loc.coeffs = cur.coeffs;
        loc.rational = cur.rational;
        for (int a = 0; a < 3; ++a) {
            loc.inv[a] = cur.inv[a];
            loc.s[a] = (p[a] - cur.lo[a]) * cur.inv[a];
        }
    } else {
        // The box straight into the cursor (a local array copied over would be written as
        // scalars and read back as pairs, which stalls on store forwarding).
        if (!locate(p, loc, cur.lo, cur.hi)) return false;
        for (int a = 0; a < 3; ++a) cur.inv[a] = loc.inv[a];
        cur.coeffs = loc.coeffs;
        cur.rational = loc.rational;
    }
    if (mDouble) evalAt<double>(loc, order, out);
    else evalAt<float>(loc, order, out);
    return true;
}

void BezierField::evalBatch(const Vec3d* p, size_t n, int order, EvalResult* out, uint8_t* inside) const
{
    if (mDouble) evalBatchT<double>(p, n, order, out, inside);
    else evalBatchT<float>(p, n, order, out, inside);
}

bool BezierField::eval(const Vec3d& p, int order, EvalResult& out) const
{
    return mDouble ? evalT<double>(p, order, out) : evalT<float>(p, order, out);
}

double BezierField::basisSum(const Vec3d& p) const
{
    Location loc;
    if (!locate(p, loc)) return 0.0;
    if (!loc.rational) return 1.0;
    const size_t off = 64 * size_t(mChannels);
    if (mDouble) {
        Basis<double> B;
        basisAt<0>(loc.s, B);
        double r[10];
        contract<0>(reinterpret_cast<const double*>(loc.coeffs) + off, B, r);
        return r[0];
    }
    Basis<float> B;
    basisAt<0>(loc.s, B);
    float r[10];
    contract<0>(reinterpret_cast<const float*>(loc.coeffs) + off, B, r);
    return double(r[0]);
}

} // namespace model
} // namespace tsvdb
