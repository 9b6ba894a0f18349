// SPDX-License-Identifier: Apache-2.0
/// @file BezierField.h
/// @brief Bezier extraction of a T-spline attribute: per element, the tricubic Bernstein
/// coefficients of the numerator (one set per channel) and, where the basis does not sum to
/// one, of the denominator sum_a B_a (METHOD.md section 4).
///
/// Evaluation walks a compact copy of the octree (4 bytes per node) to a 16-byte cell record
/// (element counts, denominator flag, breakpoints, offset), scans at most a few breakpoints
/// and contracts 64 coefficients per channel separably: no search over anchors. Tree and
/// records are small enough to stay in cache; the coefficients of a cell are contiguous and
/// 64-byte aligned, so a lookup costs one miss of 4 (8 with a denominator) adjacent lines. Cells in which the basis
/// sums to one everywhere (everywhere away from T-junction neighbourhoods, since the boundary
/// is clamped) store no denominator and skip the division.
///
/// Coefficients are stored as float or double (Precision); float halves memory and memory
/// traffic at a relative error near 1e-7, matching float32 control values.
///
/// Extraction is eager (every element, in parallel, when built) or lazy: a renderer looking
/// at an opaque volume touches a fraction of the elements. Lazily, a cell is cut into its
/// elements, and given storage, on the first evaluation inside it, and each element is
/// extracted on the first evaluation inside it; loading then needs no elements at all (the
/// lattice can be built without them). Lazy results are bit-identical to eager ones; only the
/// value bounds differ (see valueBounds).
#pragma once

#include <tsvdb/lattice/TLattice.h>

#include <cstdint>
#include <memory>
#include <vector>

namespace tsvdb {
namespace model {

using Vec3d = openvdb::math::Vec3d;

/// Maximum channels of one attribute (scalar or RGB/vector).
constexpr int kMaxChannels = 3;

/// How an attribute is made ready for evaluation: Bezier coefficients for every element when
/// it is built (Eager), or per element on the first evaluation inside it (Lazy; evaluation
/// stays thread-safe); or no Bezier elements at all but bricks of uniform B-spline coefficients
/// per 8^3 block (Bricks, see BrickField.h: float coefficients, memory in proportion to the
/// blocks, nothing extracted while evaluating; what a renderer wants).
enum class Extraction : uint8_t { Eager = 0, Lazy = 1, Bricks = 2 };

/// Value and derivatives of all channels of an attribute at one point, in the coordinates
/// the evaluation was asked in (index or world). Hessian order: xx, yy, zz, xy, xz, yz.
struct EvalResult {
    double value[kMaxChannels] = {0, 0, 0};
    double grad[kMaxChannels][3] = {};
    double hess[kMaxChannels][6] = {};
};

/// Channel @a c of @a out from the sums @a r of the numerator (value, x, y, z, xx, yy, zz, xy,
/// xz, yz) and, unless @a d is null (the basis sums to one), the same sums of the denominator:
/// M = N / D by the quotient rule, derivatives up to @a Order. Shared by the evaluation forms
/// so that they divide alike.
template <int Order> inline void storeQuotient(const double* r, const double* d, int c, EvalResult& out)
{
    if (!d) {
        out.value[c] = r[0];
        if (Order >= 1)
            for (int a = 0; a < 3; ++a) out.grad[c][a] = r[1 + a];
        if (Order >= 2)
            for (int h = 0; h < 6; ++h) out.hess[c][h] = r[4 + h];
        return;
    }
    const double iw = 1.0 / d[0];
    const double m = r[0] * iw;
    out.value[c] = m;
    if (Order >= 1) {
        double g[3];
        for (int a = 0; a < 3; ++a) g[a] = out.grad[c][a] = (r[1 + a] - m * d[1 + a]) * iw;
        if (Order >= 2) {
            static const int ha[6] = {0, 1, 2, 0, 0, 1}, hb[6] = {0, 1, 2, 1, 2, 2};
            for (int h = 0; h < 6; ++h)
                out.hess[c][h] = (r[4 + h] - m * d[4 + h] - g[ha[h]] * d[1 + hb[h]] - g[hb[h]] * d[1 + ha[h]]) * iw;
        }
    }
}

class BezierField {
public:
    BezierField() = default;

    /// Extract from @a lattice (built) and control values laid out anchor-major
    /// (control[a * channels + c]); coefficients kept as double or float.
    void build(const lattice::TLattice& lattice, const double* control, int channels,
               bool doublePrecision = true, bool threaded = true);
    /// Prepare lazy extraction: each cell's elements and each element's coefficients on the
    /// first evaluation inside them. @a lattice may be built without elements (build(false)).
    /// The field keeps @a lattice and a copy of @a control. Copies of the field share what has
    /// been extracted.
    void buildLazy(std::shared_ptr<const lattice::TLattice> lattice, const double* control, int channels,
                   bool doublePrecision = true);
    bool isLazy() const { return bool(mLazy); }

    int channels() const { return mChannels; }
    bool isDoublePrecision() const { return mDouble; }
    /// Number of Bezier elements; with lazy extraction, of the cells cut so far (a cell is cut
    /// into its elements on the first evaluation inside it).
    size_t elementCount() const;
    /// Cells of the lattice, and of those the cells cut into elements (all unless lazy).
    size_t cellCount() const;
    size_t cutCellCount() const;
    /// Number of elements that carry a denominator (all elements of a cell do if one does);
    /// with lazy extraction, of the elements extracted so far.
    size_t rationalElementCount() const;
    /// Elements whose coefficients exist: elementCount() unless extraction is lazy.
    size_t extractedElementCount() const;
    /// Bytes held by the evaluation structures (with lazy extraction, the coefficients of the
    /// cells extracted so far).
    size_t memoryBytes() const;

    /// Evaluate at index-space point @a p. @a order: 0 values, 1 + gradient, 2 + Hessian.
    /// @return false (and @a out untouched) when @a p lies outside the domain.
    bool eval(const Vec3d& p, int order, EvalResult& out) const;
    /// The element of the last evaluation through it (one per ray or per thread, never shared
    /// between threads): a point inside the same element skips the search for it.
    struct Cursor {
        double lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0}; ///< element box, hi exclusive
        double inv[3] = {0, 0, 0};
        const uint8_t* coeffs = nullptr; ///< null: nothing cached
        bool rational = false;
    };
    /// As eval(p, order, out), bit for bit, through @a cursor (which it updates). The cursor
    /// belongs to this field (and its copies).
    bool eval(const Vec3d& p, int order, EvalResult& out, Cursor& cursor) const;
    /// Evaluate @a n points: out[i] as eval(p[i]); inside[i] = whether p[i] is in the domain.
    /// Processes chunks of points, prefetching each chunk's coefficients before contracting
    /// them, which hides most of the memory latency of incoherent queries.
    void evalBatch(const Vec3d* p, size_t n, int order, EvalResult* out, uint8_t* inside) const;
    /// Values at many points without keeping what is extracted, for passes that visit each
    /// element once or a few times (a fit's error at every sample, its warm start at every
    /// anchor): a lazy field keeps every element it extracts, which for millions of control
    /// points is gigabytes, while a Streamer extracts the cells its points fall in into its own
    /// scratch, one cell at a time, and forgets them. Values are eval()'s bit for bit (see the
    /// constructor for the direct mode). One per
    /// thread; the field must outlive it. On an eager field it simply evaluates.
    class Streamer {
    public:
        /// With @a direct, the points of a cell that is one element and holds at most
        /// kDirectPoints of them are evaluated from the element's anchors directly (the sum
        /// of control value times basis product, over the sum of the basis products), without
        /// extracting the element: for 1-voxel cells, which hold one sample each, that is a
        /// few times cheaper. Values then agree with eval() to rounding, not bit for bit.
        explicit Streamer(const BezierField& field, bool direct = false);
        static constexpr size_t kDirectPoints = 8;
        ~Streamer();
        Streamer(const Streamer&) = delete;
        Streamer& operator=(const Streamer&) = delete;
        /// values[i * channels + c] at p[i] and inside[i] (whether p[i] lies in the domain;
        /// values untouched where not). The points are visited grouped by cell (the order of
        /// the input within a cell), so each cell is extracted once per call.
        void values(const Vec3d* p, size_t n, double* values, uint8_t* inside);

    private:
        struct Impl;
        std::unique_ptr<Impl> mImpl;
    };

    /// Value of the denominator (sum of the basis functions) at @a p; 0 outside the domain.
    double basisSum(const Vec3d& p) const;
    /// Bounds per channel of the field over the index box [lo, hi] (clipped to the domain):
    /// the range of the Bernstein coefficients (ratios to the denominator's in rational cells)
    /// of every cell the box touches, which contain the field by the convex-hull property.
    /// With lazy extraction (which this must not trigger, nor depend on) the range of the
    /// control values of the anchors whose support meets those cells (on a lattice built
    /// without element anchors, meets the bounding box of those cells, read from the roots'
    /// anchor lists so that no cell list is made): wider, by the same convex-hull property
    /// (the field is a convex combination of them there).
    /// @return false (outputs untouched) when the box misses the domain.
    bool valueBounds(const Vec3d& lo, const Vec3d& hi, double* vmin, double* vmax) const;

private:
    struct CellRecord {
        uint64_t offset = 0;     ///< byte offset of the cell's coefficients in mBlocks
        uint8_t count[3] = {1, 1, 1};
        uint8_t rational = 0;    ///< elements of this cell store a denominator
        uint32_t firstBreak = 0; ///< into mBreaks
    };
    static_assert(sizeof(CellRecord) == 16, "cell record must be 16 bytes");
    /// Where a point falls: its element's coefficients and local coordinates.
    struct Location {
        const uint8_t* coeffs; ///< first coefficient of the element
        bool rational;
        double s[3];   ///< local parameters in [0, 1]
        double inv[3]; ///< 1 / element size
    };
    /// One octree node. Internal: child = first child (>= 0). Leaf: child = kLeafSingle
    /// (+ 1 if rational) with info = the cell's coefficient offset in 64-byte lines, or
    /// kLeafMulti with info = cell index (cells cut into several elements, see mCells).
    struct TreeEntry {
        int32_t child;
        uint32_t info;
    };
    /// kLeafLazy: a single-element cell not yet extracted (info = cell index); it becomes
    /// kLeafSingle(Rational) once extracted. Entries are read and written atomically.
    static constexpr int32_t kLeafSingle = -2, kLeafSingleRational = -1, kLeafMulti = -3, kLeafLazy = -4;
    TreeEntry entryAt(size_t n) const
    {
        TreeEntry t;
        __atomic_load(&mTree[n], &t, __ATOMIC_ACQUIRE);
        return t;
    }
    /// Lazy extraction: cut cell @a cell into elements, with storage for it (and when it is
    /// one element, extract it), once; @return its leaf entry (kLeafSingle(Rational) or kLeafMulti).
    TreeEntry ensureCell(size_t cell) const;
    /// Lazy extraction: make sure element @a local (box [lo, hi]) of the cut cell @a cell, one of
    /// several, is extracted (each into storage of its own size); @return whether it is rational.
    bool ensureElement(size_t cell, size_t local, const int32_t lo[3], const int32_t hi[3]) const;
    /// Domain, channels and precision from @a lat, and with @a elements its breakpoints and
    /// element count (lazily they are made per cell).
    void setHeader(const lattice::TLattice& lat, int channels, bool doublePrecision, bool elements);
    /// Byte offset of each cell's coefficients (ncell + 1 entries) with room for rational
    /// elements everywhere: eager extraction's staging layout.
    std::vector<uint64_t> rationalLayout(const lattice::TLattice& lat) const;
    /// The octree copy, from the cell records (lazy: every leaf starts pending).
    void buildTree(const lattice::TLattice& lat, bool lazy);
    /// @a boxLo, @a boxHi (when given): the element's box, hi exclusive.
    bool locate(const Vec3d& p, Location& loc, double* boxLo = nullptr, double* boxHi = nullptr) const;
    template <typename T> bool evalT(const Vec3d& p, int order, EvalResult& out) const;
    template <typename T> void evalAt(const Location& loc, int order, EvalResult& out) const;
    template <typename T> void evalBatchT(const Vec3d* p, size_t n, int order, EvalResult* out,
                                          uint8_t* inside) const;
    /// Coefficients per element of a cell.
    size_t blockSize(bool rational) const { return size_t(mChannels + (rational ? 1 : 0)) * 64; }


    int mChannels = 0;
    bool mDouble = true;
    lattice::Coord mOrigin;
    int32_t mRootSize = 1;
    lattice::Coord mRootCounts;
    mutable std::vector<TreeEntry> mTree; ///< lazy leaves are replaced once extracted
    std::vector<CellRecord> mCells;
    std::vector<int32_t> mBreaks;
    /// Coefficients, each cell starting on a cache line (64-byte aligned; no huge-page advice,
    /// see Buffer::allocate).
    struct Buffer {
        std::shared_ptr<uint8_t> data;
        size_t bytes = 0;
        void allocate(size_t n, bool zero = true);
    };
    Buffer mBlocks;
    size_t mElementCount = 0, mRationalElements = 0;
    struct Arena;
    struct LazyState;
    std::shared_ptr<LazyState> mLazy; ///< null when extraction was eager
};

} // namespace model
} // namespace tsvdb
