// SPDX-License-Identifier: Apache-2.0
/// @file TLattice.h
/// @brief Octree T-lattice over a box in voxel (index) units, its anchors, local knot
/// vectors and Bezier elements (METHOD.md section 3).
///
/// The domain is a grid of nx x ny x nz root cells of edge R (a power of two), each the root
/// of an octree. Leaf cells tile the domain; splitting a leaf at its centre makes eight
/// children. Every leaf corner (T-junctions included) is an anchor carrying one control value
/// per channel. Knots are integers (cells are at least one voxel wide) and are inferred per
/// anchor by walking the axis-parallel lines through it (Sederberg et al. 2003).
///
/// Boundary treatment (documented choice, METHOD.md 3): clamped ends of multiplicity four.
/// Where the walk from an anchor reaches the domain boundary the boundary knot is repeated;
/// in addition every vertex on the boundary carries a zero-width layer of phantom anchors
/// whose knot vector in the boundary axis is [lo, lo, lo, lo, u3] (or [u1, hi, hi, hi, hi]).
/// On a lattice without T-junctions this gives exactly the clamped tensor-product cubic
/// B-spline space (n + 3 functions per axis for n cells), so the model interpolates its
/// boundary control values and the basis sums to one without normalisation; on lattices with
/// T-junctions the model is normalised rationally (see model/TSplineVolume.h).
///
/// Bezier elements: inside a leaf cell, the knot planes of the covering basis functions can
/// cut the cell further; the cell is split into a small tensor grid of elements, on each of
/// which every covering basis function is one tricubic polynomial.
#pragma once

#include <openvdb/math/Coord.h>
#include <openvdb/math/Vec3.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

namespace tsvdb {
namespace lattice {

using Coord = openvdb::math::Coord;
using Vec3d = openvdb::math::Vec3d;

/// std::allocator whose value-initialisation leaves trivial types uninitialised, so that
/// resize() of an array about to be overwritten in parallel neither zero-fills it serially nor
/// faults its pages in on one thread.
template <typename T> struct DefaultInitAllocator : std::allocator<T> {
    template <typename U> struct rebind { using other = DefaultInitAllocator<U>; };
    using std::allocator<T>::allocator;
    template <typename U> void construct(U* p) noexcept(std::is_nothrow_default_constructible<U>::value)
    {
        ::new (static_cast<void*>(p)) U;
    }
    template <typename U, typename... Args> void construct(U* p, Args&&... args)
    {
        ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
    }
};

/// Component-wise c * s (openvdb::Coord has no scalar product).
inline Coord scaled(const Coord& c, int32_t s) { return Coord(c[0] * s, c[1] * s, c[2] * s); }

/// Integer knot vector t0..t4 of one axis of one anchor.
using IntKnots = std::array<int32_t, 5>;

/// One anchor: a lattice vertex (or a phantom copy of a boundary vertex) and its knots.
struct Anchor {
    Coord position;
    /// Per axis: 0 for a real anchor, -1 / +1 for the phantom layer beyond the low / high
    /// boundary (only on axes where the position lies on that boundary).
    std::array<int8_t, 3> phantom{{0, 0, 0}};
    std::array<IntKnots, 3> knots;

    bool isPhantom() const { return phantom[0] != 0 || phantom[1] != 0 || phantom[2] != 0; }
    /// Support box [t0, t4] per axis.
    Coord supportMin() const { return Coord(knots[0][0], knots[1][0], knots[2][0]); }
    Coord supportMax() const { return Coord(knots[0][4], knots[1][4], knots[2][4]); }
};

/// An axis-aligned integer box [lo, hi] (hi exclusive for cells, knot-aligned).
struct IntBox {
    Coord lo, hi;
    Coord extent() const { return hi - lo; }
};

/// One octree node; leaves are the lattice cells.
struct Node {
    Coord origin;
    int32_t size = 0;
    int32_t firstChild = -1; ///< index of the first of 8 children, or -1 for a leaf
    int32_t parent = -1;
    int32_t leaf = -1; ///< leaf (cell) number when a leaf and the lattice is built
    bool isLeaf() const { return firstChild < 0; }
    IntBox box() const { return {origin, origin + Coord(size)}; }
};

/// Bezier elements of one leaf cell: a tensor grid of n[0] x n[1] x n[2] boxes.
struct CellElements {
    uint32_t firstElement = 0;
    std::array<uint8_t, 3> count{{1, 1, 1}};
    uint32_t firstBreak = 0; ///< into breakpoints(): count[0]-1, count[1]-1, count[2]-1 values
};

class LeafLocator;
class FaceMasks;

class TLattice {
public:
    /// @param origin     lowest corner of the domain (voxel index units)
    /// @param rootSize   edge of a root cell, a power of two >= 1
    /// @param rootCounts number of root cells per axis, each >= 1
    TLattice(const Coord& origin, int32_t rootSize, const Coord& rootCounts);
    TLattice() : TLattice(Coord(0), 1, Coord(1)) {}

    /// Check domain parameters without allocating. @throw ValueError naming the problem.
    static void checkDomain(const Coord& origin, int32_t rootSize, const Coord& rootCounts);

    /// @name Domain
    /// @{
    const Coord& origin() const { return mOrigin; }
    int32_t rootSize() const { return mRootSize; }
    const Coord& rootCounts() const { return mRootCounts; }
    IntBox domain() const { return {mOrigin, mOrigin + scaled(mRootCounts, mRootSize)}; }
    /// @}

    /// @name Octree structure and refinement
    /// @{
    const std::vector<Node>& nodes() const { return mNodes; }
    int32_t rootCount() const { return int32_t(mRootCounts[0]) * mRootCounts[1] * mRootCounts[2]; }
    /// Split leaf node @a node at its centre. Invalidates anchors and elements until build().
    /// @throw ValueError if the node is not a leaf or has size 1.
    void split(int32_t node);
    /// Split every leaf whose size exceeds @a cellSize (a power of two).
    void refineUniform(int32_t cellSize);
    /// Split leaves until no leaf has a neighbour (across a face, edge or corner) more than
    /// twice its size: a 2:1 graded octree. Returns the number of splits.
    /// With @a firstNode > 0 the octree was graded before nodes firstNode.. were added (by
    /// split()): only the leaves among those can be too small for a neighbour, so only they
    /// (and the leaves grading adds) are checked, not every leaf. The result is the same.
    size_t balance(size_t firstNode = 0);
    /// Depth of the deepest leaf below its root (0 = unrefined).
    int maxDepth() const;
    /// @}

    /// Compute leaves, anchors, knot vectors and Bezier elements. Cheap to call when current.
    /// With @a elementAnchors false, only the cells, the anchors and their knot vectors (and per
    /// root the anchors whose support meets it) are computed: a cell's anchors (cellAnchorsBegin)
    /// and its cuts into elements (cellCuts) are made on demand, for consumers that visit few
    /// cells, such as lazy Bezier extraction. The element-indexed queries (elementCount,
    /// cellElements, elementBox, breakpoints, elementAt, elementsInSupport, validate) then need
    /// a later build(true), which completes the lattice.
    void build(bool elementAnchors = true);
    bool isBuilt() const { return mBuilt; }
    /// Compute only the anchor keys (anchorKeys(), anchorCount()): no cells, knots or elements.
    /// For consumers that need to know which anchors exist but evaluate through another form
    /// (a BrickField, with its own knot lookups); a build() does this too.
    void buildKeys();
    /// The same from a leaf locator of this lattice (LeafLocator::vertexKeys: the vertices in
    /// key order from its per-voxel leaf sizes, with no per-leaf corner set and no sort), or as
    /// buildKeys() when the locator has no map (needsLattice()) or the domain has over 64
    /// points per leaf (a large, mostly coarse domain, where the planes would cost more).
    /// With @a releaseOctree, when the keys come from the locator's map, the octree is freed
    /// before they are built (the map is all they need, and the octree is the largest part
    /// of the lattice): the lattice is then left holding only its keys, for a caller that
    /// takes them (releaseAnchorKeys()) and drops it, such as the evaluation-only read.
    void buildKeys(const LeafLocator& locator, bool releaseOctree = false);
    /// The anchor keys of the structure @a locator was built from (LeafLocator's constructor
    /// from structure bits), for a lattice without its octree: the vertex keys of the
    /// locator's map. The lattice keeps no octree (only its keys are valid).
    void buildKeysWithoutOctree(const LeafLocator& locator);
    /// Whether anchorKeys() is current (after build() or buildKeys()).
    bool hasAnchorKeys() const { return mKeysBuilt; }
    /// Whether the elements and their anchor lists are available (a full build).
    bool hasElementAnchors() const { return mBuilt && !mCellAnchorsOnly; }

    /// @name Cells (leaves); valid after build()
    /// @{
    size_t cellCount() const { return mLeaves.size(); }
    int32_t cellNode(size_t cell) const { return mLeaves[cell]; }
    IntBox cellBox(size_t cell) const { return mNodes[mLeaves[cell]].box(); }
    /// Cell containing point @a p (index space); cells are half-open except at the domain's
    /// upper faces. Returns -1 outside the domain.
    int32_t cellAt(const Vec3d& p) const;
    /// Leaf node containing integer point @a p, ties on cell faces broken toward @a dir
    /// (each component -1 or +1). -1 if that side is outside the domain.
    int32_t leafNodeAt(const Coord& p, const std::array<int, 3>& dir) const;
    /// The four leaves leafNodeAt(p, dir) with dir[axis] = sgn and both signs on the other axes
    /// (out[q]: bit 0 = +(axis+1), bit 1 = +(axis+2)), in one descent.
    void leavesAround(const Coord& p, int axis, int sgn, int32_t out[4]) const;
    /// leafNodeAt(p, dir) for the eight sign combinations (out[q]: bit a = + along axis a),
    /// in one descent that splits only where p lies on a splitting plane.
    void leavesAroundVertex(const Coord& p, int32_t out[8]) const;
    /// Cells whose interior overlaps the open box (lo, hi).
    std::vector<int32_t> cellsOverlapping(const IntBox& box) const;
    /// @}

    /// @name Anchors; valid after build()
    /// @{
    const std::vector<Anchor>& anchors() const { return mAnchors; }
    /// Anchors of the lattice (after build() or buildKeys()).
    size_t anchorCount() const { return mAnchorKeys.size(); }
    /// Bits per axis of an anchor key.
    static constexpr int kAnchorKeyBits = 19;
    /// Phantom code of a real anchor in an anchor key.
    static constexpr uint64_t kRealAnchorCode = 13;
    /// The anchors' keys, parallel to anchors() and strictly increasing:
    /// ((x << 2B) | (y << B) | z) << 5 | code, where (x, y, z) is the position relative to
    /// origin(), B = kAnchorKeyBits and code = (phantom[0] + 1) + 3 (phantom[1] + 1) +
    /// 9 (phantom[2] + 1). Eight bytes per anchor: scans that need only positions read these
    /// instead of the 76-byte anchors.
    const std::vector<uint64_t>& anchorKeys() const { return mAnchorKeys; }
    /// Hand the anchor keys over (a consumer that needs nothing else of the lattice); the
    /// lattice is then as after a change of its octree: unbuilt, without keys.
    std::vector<uint64_t> releaseAnchorKeys();
    /// Index of the anchor at @a position with phantom code @a phantom, or -1.
    int64_t findAnchor(const Coord& position, const std::array<int8_t, 3>& phantom = {{0, 0, 0}}) const;
    /// findAnchor for a real (not phantom) anchor, searching from the anchor index @a hint by
    /// galloping outward and leaving @a hint at the position found: a run of queries that moves
    /// little between calls (such as the same offset from anchors taken in index order) costs
    /// O(log distance) each, in cache, instead of a search over every anchor.
    int64_t findAnchorNear(const Coord& position, size_t& hint) const;
    /// Cells covered (interior overlap) by the support of anchor @a a.
    std::vector<int32_t> cellsInSupport(size_t a) const;
    /// Bezier elements inside the support of anchor @a a (where its basis function is non-zero).
    std::vector<uint32_t> elementsInSupport(size_t a) const;
    /// Anchors whose support covers point @a p (basis value may be zero on the boundary).
    std::vector<uint32_t> anchorsCovering(const Vec3d& p) const;
    /// Anchors whose support overlaps the interior of cell @a cell.
    std::vector<uint32_t> anchorsCoveringCell(size_t cell) const;
    /// Support box of anchor @a a ([t0, t4] per axis).
    const IntBox& support(size_t a) const { return mSupports[a]; }
    /// Greville abscissa (average of the three inner knots per axis) of anchor @a a.
    Vec3d greville(size_t a) const;
    /// @}

    /// @name Bezier elements; valid after build()
    /// @{
    size_t elementCount() const { return mElementBoxes.size(); }
    const IntBox& elementBox(size_t e) const { return mElementBoxes[e]; }
    const CellElements& cellElements(size_t cell) const { return mCellElements[cell]; }
    const std::vector<int32_t>& breakpoints() const { return mBreaks; }
    /// Element containing @a p (same tie rules as cellAt), or -1 outside the domain.
    int64_t elementAt(const Vec3d& p) const;
    /// Element containing @a p inside cell @a cell (p must lie in the cell's closed box).
    uint32_t elementInCell(size_t cell, const Vec3d& p) const;
    /// Anchors whose basis function is non-zero on element @a e (CSR range, ascending);
    /// requires hasElementAnchors().
    const uint32_t* elementAnchorsBegin(size_t e) const { return mElemAnchors.data() + mElemAnchorOffsets[e]; }
    const uint32_t* elementAnchorsEnd(size_t e) const { return mElemAnchors.data() + mElemAnchorOffsets[e + 1]; }
    size_t elementAnchorCount(size_t e) const { return mElemAnchorOffsets[e + 1] - mElemAnchorOffsets[e]; }
    /// Without element anchors: the anchors whose basis function is non-zero on the element box
    /// @a eb inside cell @a cell (ascending), without copying where they are stored: the cell's
    /// list when @a wholeCell (the element is the cell), or else the cell's list filtered into
    /// @a scratch.
    std::pair<const uint32_t*, const uint32_t*> cellElementAnchors(size_t cell, const IntBox& eb, bool wholeCell,
                                                                   std::vector<uint32_t>& scratch) const;
    /// The cuts (as cellCuts) of cell box @a cb by the knot vectors knots(i, axis) of @a n
    /// anchors covering it: for callers that hold the knot vectors in a more compact form.
    template <typename KnotsOf>
    static void cutCell(const IntBox& cb, size_t n, const KnotsOf& knots, std::array<std::vector<int32_t>, 3>& cuts)
    {
        // Knots strictly inside the cell cut it. Knots are integers: a 1-voxel cell is never
        // cut; up to 64 voxels the cuts are bits of a mask (in order).
        const int32_t edge = cb.hi[0] - cb.lo[0];
        if (edge > 1 && edge <= 64) {
            uint64_t mask[3] = {0, 0, 0};
            const uint32_t span = uint32_t(edge - 1);
            for (size_t i = 0; i < n; ++i)
                for (int ax = 0; ax < 3; ++ax)
                    for (int32_t k : knots(i, ax)) {
                        const uint32_t off = uint32_t(k - cb.lo[ax]);
                        mask[ax] |= (off - 1 < span ? uint64_t(1) : uint64_t(0)) << (off & 63);
                    }
            for (int ax = 0; ax < 3; ++ax) {
                cuts[size_t(ax)].clear();
                cuts[size_t(ax)].push_back(cb.lo[ax]);
                for (uint64_t m = mask[ax]; m; m &= m - 1) cuts[size_t(ax)].push_back(cb.lo[ax] + __builtin_ctzll(m));
                cuts[size_t(ax)].push_back(cb.hi[ax]);
            }
            return;
        }
        for (int ax = 0; ax < 3; ++ax) {
            std::vector<int32_t>& c = cuts[size_t(ax)];
            c.clear();
            c.push_back(cb.lo[ax]);
            if (edge > 1)
                for (size_t i = 0; i < n; ++i)
                    for (int32_t k : knots(i, ax))
                        if (k > cb.lo[ax] && k < cb.hi[ax]) c.push_back(k);
            c.push_back(cb.hi[ax]);
            std::sort(c.begin(), c.end());
            c.erase(std::unique(c.begin(), c.end()), c.end());
        }
    }
    /// The cuts of cell @a cell into Bezier elements, per axis ascending from the cell's low
    /// face to its high face (both included): the knots of the anchors covering the cell that
    /// lie strictly inside it. In either build mode (stored, or made from the cell's anchors).
    void cellCuts(size_t cell, std::array<std::vector<int32_t>, 3>& cuts) const;
    /// Anchors whose support overlaps cell @a cell (ascending); only without element anchors
    /// (null otherwise: use anchorsCoveringCell). The lists of a root's cells are made on the
    /// first call for any of them (thread-safe; the pointers stay valid while the lattice
    /// lives), so a consumer that visits a few roots never pays for the others.
    const uint32_t* cellAnchorsBegin(size_t cell) const;
    const uint32_t* cellAnchorsEnd(size_t cell) const;
    /// The cell anchor lists of one root made for the caller, not kept by the lattice: for a
    /// consumer that visits each root once, such as the fitter's assembly, so that the lists
    /// of all roots (hundreds of MB at millions of anchors) are never held together. Without
    /// element anchors.
    struct RootCellLists {
        size_t root = 0, firstCell = 0;
        std::vector<uint64_t> offset; ///< per cell of the root, into anchors
        std::vector<uint32_t> anchors;
        /// Cell @a cell's (of this root) anchors, ascending: those cellAnchorsBegin/End give.
        const uint32_t* begin(size_t cell) const { return anchors.data() + offset[cell - firstCell]; }
        const uint32_t* end(size_t cell) const { return anchors.data() + offset[cell - firstCell + 1]; }
    };
    void makeRootCellLists(size_t root, RootCellLists& out) const;
    /// cellCuts and cellElementAnchors of a cell of @a lists' root, from those lists.
    void cellCuts(size_t cell, const RootCellLists& lists, std::array<std::vector<int32_t>, 3>& cuts) const;
    std::pair<const uint32_t*, const uint32_t*> cellElementAnchors(size_t cell, const IntBox& eb, bool wholeCell,
                                                                   const RootCellLists& lists,
                                                                   std::vector<uint32_t>& scratch) const;
    /// Index (in the root grid, x fastest) of the root holding [p, p + 1) for a point @a p
    /// inside the domain.
    size_t rootIndexAt(const Coord& p) const
    {
        Coord rc;
        for (int a = 0; a < 3; ++a) rc[a] = std::min((p[a] - mOrigin[a]) / mRootSize, mRootCounts[a] - 1);
        return size_t(rootIndex(rc));
    }
    /// f(root index) for each root whose interior the open box @a box (inside the domain, such
    /// as a support) meets, z slowest.
    template <typename F> void forEachRootMeeting(const IntBox& box, const F& f) const
    {
        int32_t r0[3], r1[3];
        for (int ax = 0; ax < 3; ++ax) {
            const int32_t lo = box.lo[ax] - mOrigin[ax], hi = box.hi[ax] - mOrigin[ax];
            r0[ax] = std::min(lo / mRootSize, mRootCounts[ax] - 1);
            r1[ax] = std::min((std::max(hi, lo + 1) - 1) / mRootSize, mRootCounts[ax] - 1);
        }
        for (int32_t z = r0[2]; z <= r1[2]; ++z)
            for (int32_t y = r0[1]; y <= r1[1]; ++y)
                for (int32_t x = r0[0]; x <= r1[0]; ++x) f(size_t(rootIndex(Coord(x, y, z))));
    }
    /// Root cell containing cell @a cell (index as in the root grid, x fastest).
    int32_t rootOfCell(size_t cell) const;
    /// The box of root @a root (roots are the first nodes, in root-grid order).
    IntBox rootBox(size_t root) const { return mNodes[root].box(); }
    /// Root @a root's cells, [first, second): cells are numbered root by root. After build().
    std::pair<size_t, size_t> rootCells(size_t root) const { return {mRootCells[root], mRootCells[root + 1]}; }
    /// Anchors whose support meets the interior of root @a root (ascending), in either build
    /// mode.
    const uint32_t* rootAnchorsBegin(size_t root) const { return mRootAnchors.data() + mRootAnchorAt[root]; }
    const uint32_t* rootAnchorsEnd(size_t root) const { return mRootAnchors.data() + mRootAnchorAt[root + 1]; }
    /// @}

    /// Check the T-lattice rules (leaves tile the domain, faces are covered by neighbours,
    /// anchors at every vertex with consistent knot vectors, elements covered). Returns one
    /// message per violation; empty when valid.
    std::vector<std::string> validate() const;

    /// Recompute the knot vector of anchor @a a on axis @a axis by walking the lattice
    /// (what build() stores; exposed for tests and diagnostics).
    IntKnots inferKnots(const Coord& position, const std::array<int8_t, 3>& phantom, int axis) const;

    /// Pre-order split bits of every root (1 = split), the compact form stored in .ts files.
    std::vector<bool> structureBits() const;
    /// Rebuild the octree from structureBits(); @throw ValueError if the bits are inconsistent.
    void setStructureBits(const std::vector<bool>& bits);

private:
    int32_t rootIndex(const Coord& rc) const
    {
        return (rc[2] * mRootCounts[1] + rc[1]) * mRootCounts[0] + rc[0];
    }
    void collectLeaves(int32_t node);
    /// The root holding p + eps dir, or -1 outside the domain.
    int32_t rootToward(const Coord& p, const std::array<int, 3>& dir) const;
    /// The leaf under node @a n holding p + eps dir (p inside n's box, ties by dir).
    int32_t descend(int32_t n, const Coord& p, const std::array<int, 3>& dir) const;
    /// The lattice vertices (the leaves' corners, mLeaves collected) as position keys
    /// ((x << 2B) | (y << B) | z, relative to the origin), sorted.
    std::vector<uint64_t, DefaultInitAllocator<uint64_t>> vertexKeys() const;
    /// mAnchorKeys, and unless @a keysOnly mAnchors and mSupports.
    void buildAnchors(bool keysOnly);
    /// buildAnchors from the vertices' keys.
    void anchorsFromVertices(bool keysOnly, const std::vector<uint64_t, DefaultInitAllocator<uint64_t>>& vertexKeys);
    void buildElements(bool elementAnchors);
    /// Cells under @a node overlapping @a box.
    void overlapRecurse(int32_t node, const IntBox& box, std::vector<int32_t>& out) const;
    /// Scratch of rootCellLists.
    struct ListScratch {
        std::vector<int32_t> hit, pairCells;
        std::vector<uint32_t> pairAnchor, count;
    };
    /// Per cell of root @a root: the anchors whose support meets it, ascending, as CSR lists
    /// @a offset (cells + 1 entries) into @a anchors.
    void rootCellLists(size_t root, ListScratch& s, std::vector<uint64_t>& offset,
                       std::vector<uint32_t>& anchors) const;
    /// The cell lists of root @a root, made on first use.
    struct RootLists {
        std::vector<uint64_t> offset;
        std::vector<uint32_t> anchors;
    };
    const RootLists& rootLists(size_t root) const;
    /// Cell @a cell's anchor list in root @a root's lists (made on first use).
    std::pair<const uint32_t*, const uint32_t*> cellAnchorSpan(size_t cell, size_t root) const;
    struct RootListCache;
    /// The cuts of cell box @a cb by the knots of anchors [abeg, aend) (see cellCuts).
    void cutsOf(const IntBox& cb, const uint32_t* abeg, const uint32_t* aend,
                std::array<std::vector<int32_t>, 3>& cuts) const;
    /// Without element anchors: cell @a cell's cuts, its anchor list from span() (called only
    /// when the cell can be cut).
    template <typename Span> void cellCutsFrom(size_t cell, Span&& span, std::array<std::vector<int32_t>, 3>& cuts) const;
    /// The anchors of cell list @a span that are non-zero on element box @a eb (see
    /// cellElementAnchors).
    std::pair<const uint32_t*, const uint32_t*> elementAnchorsFrom(std::pair<const uint32_t*, const uint32_t*> span,
                                                                   const IntBox& eb, bool wholeCell,
                                                                   std::vector<uint32_t>& scratch) const;
    /// cellsOverlapping(box) appended to @a out, unsorted (octree order).
    void appendCellsOverlapping(const IntBox& box, std::vector<int32_t>& out) const;

    Coord mOrigin;
    int32_t mRootSize;
    Coord mRootCounts;
    std::vector<Node> mNodes;
    bool mBuilt = false;
    bool mKeysBuilt = false; ///< mAnchorKeys is current

    std::vector<int32_t> mLeaves;
    std::vector<Anchor> mAnchors;
    std::vector<uint64_t> mAnchorKeys; ///< sorted, parallel to mAnchors
    /// Support boxes, parallel to mAnchors: the overlap tests read 24 bytes, not the anchor's 76.
    std::vector<IntBox> mSupports;
    std::vector<CellElements> mCellElements;
    std::vector<int32_t> mBreaks;
    std::vector<IntBox> mElementBoxes;
    std::vector<uint64_t, DefaultInitAllocator<uint64_t>> mElemAnchorOffsets;
    std::vector<uint32_t, DefaultInitAllocator<uint32_t>> mElemAnchors;
    bool mCellAnchorsOnly = false; ///< built without element anchors: cell anchors on demand
    std::vector<size_t> mRootCells; ///< root r's cells are [mRootCells[r], mRootCells[r + 1])
    /// Without element anchors: per root, the anchors whose support meets it (CSR).
    std::vector<uint64_t> mRootAnchorAt;
    std::vector<uint32_t, DefaultInitAllocator<uint32_t>> mRootAnchors;
    /// Without element anchors: the cell lists per root, made on demand (shared by copies,
    /// which have the same structure until they are rebuilt).
    std::shared_ptr<RootListCache> mRootLists;
};

/// The leaf holding any voxel of a lattice's octree, in constant time: per root whose leaves
/// differ in size a dense map of log2 leaf edges, one byte per voxel (roots of up to
/// kMaxMappedRoot voxels: at most 32 KB per such root, nothing for a root of one leaf size);
/// for larger roots, a descent of the octree. Knot inference (TLattice::inferKnots) is a few such lookups per anchor, so the knots
/// of any anchor can be found alone, in any order and in parallel, without the walks' octree
/// descents or any order over all the anchors. Needs only the octree (not a build()); valid
/// while the lattice's octree is unchanged.
class LeafLocator {
public:
    static constexpr int32_t kMaxMappedRoot = 32;
    explicit LeafLocator(const TLattice& lattice, bool threaded = true);
    /// The same straight from the pre-order structure bits of TLattice::setStructureBits for
    /// a lattice (of no structure yet) like @a shell, without building its octree (what an
    /// evaluation-only read needs: the map, then TLattice::buildKeys(const LeafLocator&)).
    /// Roots of at most kMaxMappedRoot voxels only. The locator does not need @a shell.
    /// @throw ValueError on the inconsistencies setStructureBits refuses, with its messages.
    LeafLocator(const TLattice& shell, const std::vector<bool>& bits, bool threaded = true);
    /// Whether the lattice must outlive the locator (roots above kMaxMappedRoot); otherwise
    /// the locator holds all it needs.
    bool needsLattice() const { return !mMapped; }

    /// The leaf holding voxel @a v (inside the domain): its low corner @a lo and edge @a size.
    void leaf(const Coord& v, Coord& lo, int32_t& size) const
    {
        if (!mMapped) return descend(v, lo, size);
        const int32_t rel[3] = {v[0] - mOrigin[0], v[1] - mOrigin[1], v[2] - mOrigin[2]};
        size = int32_t(1) << log2Edge(rel);
        for (int a = 0; a < 3; ++a) lo[a] = mOrigin[a] + (rel[a] & ~(size - 1));
    }
    /// One step of the knot walk: from integer point @a p (on the line through an anchor), the
    /// nearest face across @a axis beyond p in direction @a sgn of the (up to four) leaves
    /// along the line there; the domain's face when p is on it (the boundary repeats).
    int32_t step(const Coord& p, int axis, int sgn) const;
    /// The knot vectors of the real anchor at lattice vertex @a pos, per axis: what
    /// TLattice::inferKnots gives. A phantom copy's knots follow from them (see buildAnchors).
    void vertexKnots(const Coord& pos, std::array<IntKnots, 3>& out) const;
    /// vertexKnots without a lookup where they are those of a uniform grid: inside a
    /// neighbourhood of roots with one leaf edge s (most vertices of a refined region), two
    /// steps of s each way, clamped at the domain's faces. @return false (and @a out
    /// untouched) elsewhere, or without the map.
    bool uniformKnots(const Coord& pos, std::array<IntKnots, 3>& out) const
    {
        if (!mMapped) return false;
        size_t root = 0;
        for (int a = 0; a < 3; ++a)
            root = root * size_t(mRootCounts[a]) + size_t(std::min((pos[a] - mOrigin[a]) >> mLog2Root, mRootCounts[a] - 1));
        const int f = mOneAround[root];
        if (!f || (2 << (f - 1)) > (int32_t(1) << mLog2Root)) return false;
        const int32_t sp = int32_t(1) << (f - 1);
        for (int a = 0; a < 3; ++a) {
            const int32_t lo = mDomain.lo[a], hi = mDomain.hi[a], p = pos[a];
            out[size_t(a)] = {std::max(p - 2 * sp, lo), std::max(p - sp, lo), p, std::min(p + sp, hi),
                              std::min(p + 2 * sp, hi)};
        }
        return true;
    }
    /// The knot vectors of anchor (@a pos, @a phantom): TLattice::inferKnots for every axis.
    void knots(const Coord& pos, const std::array<int8_t, 3>& phantom, std::array<IntKnots, 3>& out) const;
    /// The lattice's vertices (its leaves' corners) as position keys ((x << 2B) | (y << B) | z
    /// relative to the origin, B = TLattice::kAnchorKeyBits), ascending, as TLattice computes
    /// them from its leaves. A point is a vertex iff the smallest of the leaves holding the (up
    /// to eight) voxels around it has an edge dividing all its coordinates (leaves are aligned
    /// to their edge), so the keys come plane by plane from the per-voxel leaf sizes, already
    /// in order; regions of one leaf size give their grid without a test per point. Needs the
    /// map (!needsLattice()). The result does not depend on @a threaded.
    void vertexKeys(std::vector<uint64_t, DefaultInitAllocator<uint64_t>>& out, bool threaded = true) const;

private:
    friend class FaceMasks; // reads the per-root leaf sizes
    /// log2 of the edge of the leaf holding voxel @a rel (relative to the origin; mapped roots).
    /// Scalars, not Coord arithmetic: the callers fill @a rel one axis at a time, and a vector
    /// load of such an array stalls on store forwarding.
    int log2Edge(const int32_t rel[3]) const
    {
        // Roots and voxels z fastest, as anchor keys: consecutive anchors read nearby bytes.
        const int L = mLog2Root;
        const size_t root = size_t(((rel[0] >> L) * mRootCounts[1] + (rel[1] >> L)) * mRootCounts[2] + (rel[2] >> L));
        const int32_t at = mRootAt[root];
        if (at < 0) return -1 - at; // a root whose leaves have one size
        const int32_t m = (int32_t(1) << L) - 1;
        return mLevels[(size_t(at) << (3 * L)) + ((size_t(rel[0] & m) << L | size_t(rel[1] & m)) << L | size_t(rel[2] & m))];
    }
    void descend(const Coord& v, Coord& lo, int32_t& size) const;
    /// The maps from forEachLeaf(lattice root r, fn), which calls fn(leaf origin
    /// relative to the root's, leaf edge, log2 of it) for every leaf of root r.
    template <class ForEachLeaf> void buildMaps(int32_t rootSize, const ForEachLeaf& forEachLeaf, bool threaded);
    template <int A> int32_t stepAlong(const Coord& p, int sgn) const;
    const TLattice* mLattice;
    Coord mOrigin, mRootCounts;
    IntBox mDomain;
    int mLog2Root = 0;
    bool mMapped = false;
    /// Per root (z fastest): its map (mLevels from at << 3 log2(root size)) when its leaves
    /// differ in size, else -1 - log2 of their one size (no map: most roots, read in cache).
    std::vector<int32_t> mRootAt;
    std::vector<uint8_t> mLevels; ///< per voxel of a refined root (z fastest): log2 of its leaf's edge
    /// Per root (z fastest): 1 + log2 of the one leaf edge s of it and its (up to 26)
    /// neighbours when they share one, else 0. The voxels around any point of such a root lie
    /// in them, so its vertices are its points on the grid of spacing s (vertexKeys), and when
    /// also 2 s <= the root size, they have the knots of that uniform grid, clamped at the
    /// domain's faces (vertexKnots).
    std::vector<uint8_t> mOneAround;
};

/// Knot vector as doubles.
inline std::array<double, 5> toDouble(const IntKnots& k)
{
    return {double(k[0]), double(k[1]), double(k[2]), double(k[3]), double(k[4])};
}

} // namespace lattice
} // namespace tsvdb
