// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/lattice/TLattice.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <tbb/parallel_sort.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <memory>
#include <mutex>
#include <sstream>

namespace tsvdb {
namespace lattice {

namespace {

/// Whether the open boxes @a s and @a b overlap.
inline bool boxesMeet(const IntBox& s, const IntBox& b)
{
    for (int ax = 0; ax < 3; ++ax)
        if (!(s.lo[ax] < b.hi[ax] && b.lo[ax] < s.hi[ax])) return false;
    return true;
}

constexpr int kKeyBits = TLattice::kAnchorKeyBits; // per axis: domains up to 2^19 - 1 voxels per axis
constexpr int64_t kMaxExtent = (int64_t(1) << kKeyBits) - 1;

/// Leaves of an octree of @a roots roots in @a nodes: every split adds 8 nodes, 7 leaves.
size_t leafCount(const std::vector<Node>& nodes, int32_t roots)
{
    return nodes.size() - (nodes.size() - size_t(roots)) / 8;
}

bool isPowerOfTwo(int64_t v) { return v > 0 && (v & (v - 1)) == 0; }

constexpr int phantomCode(const std::array<int8_t, 3>& ph)
{
    return (ph[0] + 1) + 3 * (ph[1] + 1) + 9 * (ph[2] + 1);
}

static_assert(phantomCode({{0, 0, 0}}) == int(TLattice::kRealAnchorCode), "real anchor code");

std::string str(const Coord& c)
{
    std::ostringstream os;
    os << "(" << c[0] << "," << c[1] << "," << c[2] << ")";
    return os.str();
}

} // namespace

void TLattice::checkDomain(const Coord& origin, int32_t rootSize, const Coord& rootCounts)
{
    if (!isPowerOfTwo(rootSize))
        throw ValueError("lattice root cell size " + std::to_string(rootSize) +
                         " is not a power of two");
    for (int a = 0; a < 3; ++a) {
        if (rootCounts[a] < 1)
            throw ValueError("lattice root count " + str(rootCounts) + " must be >= 1 per axis");
        const int64_t extent = int64_t(rootCounts[a]) * rootSize;
        if (extent > kMaxExtent)
            throw ValueError("lattice domain extent " + std::to_string(extent) +
                             " exceeds the supported " + std::to_string(kMaxExtent) + " voxels");
        if (int64_t(origin[a]) + extent > INT32_MAX || int64_t(origin[a]) < INT32_MIN / 2)
            throw ValueError("lattice domain at " + str(origin) + " overflows 32-bit coordinates");
    }
    if (int64_t(rootCounts[0]) * rootCounts[1] * rootCounts[2] > (int64_t(1) << 27))
        throw ValueError("lattice has more than 2^27 root cells " + str(rootCounts) +
                         "; use larger root cells");
}

TLattice::TLattice(const Coord& origin, int32_t rootSize, const Coord& rootCounts)
    : mOrigin(origin), mRootSize(rootSize), mRootCounts(rootCounts)
{
    checkDomain(origin, rootSize, rootCounts);
    const int32_t n = rootCount();
    mNodes.reserve(size_t(n));
    for (int32_t k = 0; k < rootCounts[2]; ++k)
        for (int32_t j = 0; j < rootCounts[1]; ++j)
            for (int32_t i = 0; i < rootCounts[0]; ++i) {
                Node nd;
                nd.origin = origin + scaled(Coord(i, j, k), rootSize);
                nd.size = rootSize;
                mNodes.push_back(nd);
            }
}

void TLattice::split(int32_t node)
{
    if (node < 0 || size_t(node) >= mNodes.size())
        throw ValueError("split: node " + std::to_string(node) + " does not exist");
    const Node nd = mNodes[size_t(node)];
    if (!nd.isLeaf()) throw ValueError("split: node " + std::to_string(node) + " is not a leaf");
    if (nd.size < 2)
        throw ValueError("split: cell at " + str(nd.origin) + " is one voxel and cannot split");
    const int32_t half = nd.size / 2;
    const int32_t first = int32_t(mNodes.size());
    for (int c = 0; c < 8; ++c) {
        Node ch;
        ch.origin = nd.origin + Coord((c & 1) ? half : 0, (c & 2) ? half : 0, (c & 4) ? half : 0);
        ch.size = half;
        ch.parent = node;
        mNodes.push_back(ch);
    }
    mNodes[size_t(node)].firstChild = first;
    mBuilt = false;
    mKeysBuilt = false;
}

void TLattice::refineUniform(int32_t cellSize)
{
    if (!isPowerOfTwo(cellSize)) throw ValueError("refineUniform: size must be a power of two");
    for (size_t n = 0; n < mNodes.size(); ++n) // grows while iterating: children revisited
        if (mNodes[n].isLeaf() && mNodes[n].size > cellSize) split(int32_t(n));
}

size_t TLattice::balance(size_t firstNode)
{
    size_t splits = 0;
    // Work list: leaves whose neighbours must be checked (new leaves are appended). A split
    // makes leaves smaller, so a graded octree can only become ungraded around the new
    // (smaller) leaves: the older leaves need no check.
    std::vector<int32_t> work;
    for (size_t n = firstNode; n < mNodes.size(); ++n)
        if (mNodes[n].isLeaf()) work.push_back(int32_t(n));
    // Process small leaves first so one pass settles most of the grading.
    std::stable_sort(work.begin(), work.end(), [this](int32_t a, int32_t b) { return mNodes[size_t(a)].size < mNodes[size_t(b)].size; });
    for (size_t w = 0; w < work.size(); ++w) {
        const Node nd = mNodes[size_t(work[w])];
        if (!nd.isLeaf()) continue;
        for (int q = 0; q < 27; ++q) {
            if (q == 13) continue;
            const int d[3] = {q % 3 - 1, (q / 3) % 3 - 1, q / 9 - 1};
            Coord p;
            std::array<int, 3> dir;
            for (int a = 0; a < 3; ++a) {
                // A point on the neighbouring side: the face itself, or the cell's centre line.
                p[a] = d[a] < 0 ? nd.origin[a] : d[a] > 0 ? nd.origin[a] + nd.size : nd.origin[a] + nd.size / 2;
                dir[a] = d[a] == 0 ? (nd.size > 1 ? 1 : 1) : d[a];
            }
            if (nd.size == 1)
                for (int a = 0; a < 3; ++a)
                    if (d[a] == 0) p[a] = nd.origin[a]; // dir +1 from the low face stays inside the column
            const int32_t nb = leafNodeAt(p, dir);
            if (nb < 0) continue;
            if (mNodes[size_t(nb)].size > 2 * nd.size) {
                const int32_t first = int32_t(mNodes.size());
                split(nb);
                ++splits;
                for (int c = 0; c < 8; ++c) work.push_back(first + c);
                work.push_back(work[w]); // re-check this leaf against the new neighbours
            }
        }
    }
    return splits;
}

int TLattice::maxDepth() const
{
    int32_t minSize = mRootSize;
    for (const Node& n : mNodes)
        if (n.isLeaf()) minSize = std::min(minSize, n.size);
    int d = 0;
    while ((mRootSize >> d) > minSize) ++d;
    return d;
}

void TLattice::collectLeaves(int32_t node)
{
    Node& nd = mNodes[size_t(node)];
    if (nd.isLeaf()) {
        nd.leaf = int32_t(mLeaves.size());
        mLeaves.push_back(node);
        return;
    }
    nd.leaf = -1;
    const int32_t first = nd.firstChild;
    for (int c = 0; c < 8; ++c) collectLeaves(first + c);
}

void TLattice::build(bool elementAnchors)
{
    if (mBuilt && (!elementAnchors || !mCellAnchorsOnly)) return; // current (a full build serves both)
    if (!mBuilt) {
        mLeaves.clear();
        mLeaves.reserve(leafCount(mNodes, rootCount()));
        for (int32_t r = 0; r < rootCount(); ++r) collectLeaves(r);
        buildAnchors(/*keysOnly=*/false);
    }
    buildElements(elementAnchors);
    mBuilt = true;
    mKeysBuilt = true;
}

std::vector<uint64_t> TLattice::releaseAnchorKeys()
{
    std::vector<uint64_t> keys;
    keys.swap(mAnchorKeys);
    mBuilt = mKeysBuilt = false;
    return keys;
}

void TLattice::buildKeys()
{
    if (mKeysBuilt) return;
    mLeaves.clear();
    mLeaves.reserve(leafCount(mNodes, rootCount()));
    for (int32_t r = 0; r < rootCount(); ++r) collectLeaves(r);
    buildAnchors(/*keysOnly=*/true);
    std::vector<int32_t>().swap(mLeaves); // cells are for a build()
    mKeysBuilt = true;
}

void TLattice::buildKeys(const LeafLocator& locator, bool releaseOctree)
{
    if (mKeysBuilt) return;
    // The planes cost about the domain's points, the leaf corners (hashed, then sorted) about
    // the leaves: a large, mostly coarse domain goes the leaves' way.
    const IntBox d = domain();
    const double points = double(d.hi[0] - d.lo[0] + 1) * double(d.hi[1] - d.lo[1] + 1) * double(d.hi[2] - d.lo[2] + 1);
    const double leaves = double(leafCount(mNodes, rootCount()));
    if (locator.needsLattice() || points > 64.0 * leaves) return buildKeys();
    if (releaseOctree) std::vector<Node>().swap(mNodes);
    std::vector<uint64_t, DefaultInitAllocator<uint64_t>> vertices;
    locator.vertexKeys(vertices);
    anchorsFromVertices(/*keysOnly=*/true, vertices);
    mKeysBuilt = true;
}

void TLattice::buildKeysWithoutOctree(const LeafLocator& locator)
{
    if (locator.needsLattice()) throw ValueError("TLattice::buildKeysWithoutOctree: the locator has no map");
    std::vector<Node>().swap(mNodes);
    mBuilt = false;
    std::vector<uint64_t, DefaultInitAllocator<uint64_t>> vertices;
    locator.vertexKeys(vertices);
    anchorsFromVertices(/*keysOnly=*/true, vertices);
    mKeysBuilt = true;
}

int32_t TLattice::leafNodeAt(const Coord& p, const std::array<int, 3>& dir) const
{
    const int32_t root = rootToward(p, dir);
    return root < 0 ? -1 : descend(root, p, dir);
}

int32_t TLattice::rootToward(const Coord& p, const std::array<int, 3>& dir) const
{
    Coord rc;
    for (int a = 0; a < 3; ++a) {
        const int64_t rel = int64_t(p[a]) - mOrigin[a];
        const int64_t extent = int64_t(mRootCounts[a]) * mRootSize;
        if (rel < 0 || rel > extent) return -1;
        if ((rel == 0 && dir[a] < 0) || (rel == extent && dir[a] > 0)) return -1;
        int64_t r = rel / mRootSize;
        if (rel % mRootSize == 0 && dir[a] < 0) --r;
        rc[a] = int32_t(std::min<int64_t>(r, mRootCounts[a] - 1));
    }
    return rootIndex(rc);
}

int32_t TLattice::descend(int32_t n, const Coord& p, const std::array<int, 3>& dir) const
{
    while (!mNodes[size_t(n)].isLeaf()) {
        const Node& nd = mNodes[size_t(n)];
        const int32_t half = nd.size / 2;
        int c = 0;
        for (int a = 0; a < 3; ++a) {
            const int32_t mid = nd.origin[a] + half;
            if (p[a] > mid || (p[a] == mid && dir[a] > 0)) c |= (1 << a);
        }
        n = nd.firstChild + c;
    }
    return n;
}

void TLattice::leavesAround(const Coord& p, int axis, int sgn, int32_t out[4]) const
{
    // The four leaves leafNodeAt(p, dir) for dir[axis] = sgn and dir[b], dir[c] = +-1 share
    // their path from the root until p lies on a splitting plane of b or c: descend once and
    // branch only there.
    const int b = (axis + 1) % 3, c = (axis + 2) % 3;
    std::array<int, 3> dir;
    dir[axis] = sgn;
    bool tie = false;
    for (int a : {b, c}) {
        const int64_t rel = int64_t(p[a]) - mOrigin[a];
        if (rel % mRootSize == 0) tie = true; // root boundary: the directions pick roots
    }
    if (tie) {
        for (int q = 0; q < 4; ++q) {
            dir[b] = (q & 1) ? 1 : -1;
            dir[c] = (q & 2) ? 1 : -1;
            out[q] = leafNodeAt(p, dir);
        }
        return;
    }
    dir[b] = dir[c] = 1;
    // Same root for all four (p is strictly inside a root along b and c).
    Coord rc;
    for (int a = 0; a < 3; ++a) {
        const int64_t rel = int64_t(p[a]) - mOrigin[a];
        const int64_t extent = int64_t(mRootCounts[a]) * mRootSize;
        if (rel < 0 || rel > extent || (a == axis && ((rel == 0 && sgn < 0) || (rel == extent && sgn > 0)))) {
            out[0] = out[1] = out[2] = out[3] = -1;
            return;
        }
        int64_t r = rel / mRootSize;
        if (a == axis && rel % mRootSize == 0 && sgn < 0) --r;
        rc[a] = int32_t(std::min<int64_t>(r, mRootCounts[a] - 1));
    }
    // Descend with up to four cursors (one per (dir b, dir c) sign pair).
    int32_t cur[4];
    cur[0] = cur[1] = cur[2] = cur[3] = rootIndex(rc);
    bool done = false;
    while (!done) {
        done = true;
        for (int q = 0; q < 4; ++q) {
            const Node& nd = mNodes[size_t(cur[q])];
            if (nd.isLeaf()) continue;
            done = false;
            const int32_t half = nd.size / 2;
            int ch = 0;
            for (int a = 0; a < 3; ++a) {
                const int32_t mid = nd.origin[a] + half;
                const int d = a == axis ? sgn : (a == b ? ((q & 1) ? 1 : -1) : ((q & 2) ? 1 : -1));
                if (p[a] > mid || (p[a] == mid && d > 0)) ch |= (1 << a);
            }
            cur[q] = nd.firstChild + ch;
        }
    }
    for (int q = 0; q < 4; ++q) out[q] = cur[q];
}

int32_t TLattice::cellAt(const Vec3d& p) const
{
    Coord rc;
    for (int a = 0; a < 3; ++a) {
        const double rel = p[a] - mOrigin[a];
        const double extent = double(mRootCounts[a]) * mRootSize;
        if (!(rel >= 0.0 && rel <= extent)) return -1; // also rejects NaN
        rc[a] = std::min<int32_t>(int32_t(rel / mRootSize), mRootCounts[a] - 1);
    }
    int32_t n = rootIndex(rc);
    while (!mNodes[size_t(n)].isLeaf()) {
        const Node& nd = mNodes[size_t(n)];
        const double half = 0.5 * nd.size;
        int c = 0;
        for (int a = 0; a < 3; ++a)
            if (p[a] >= nd.origin[a] + half) c |= (1 << a);
        n = nd.firstChild + c;
    }
    return mNodes[size_t(n)].leaf;
}

void TLattice::overlapRecurse(int32_t node, const IntBox& box, std::vector<int32_t>& out) const
{
    const Node& nd = mNodes[size_t(node)];
    for (int a = 0; a < 3; ++a)
        if (!(box.lo[a] < nd.origin[a] + nd.size && nd.origin[a] < box.hi[a])) return;
    if (nd.isLeaf()) {
        out.push_back(nd.leaf);
        return;
    }
    // Descend only into the children the box overlaps: per axis the lower half when the box
    // starts below the centre, the upper half when it ends above it (children in octree order).
    int c0[3], c1[3];
    for (int a = 0; a < 3; ++a) {
        const int32_t mid = nd.origin[a] + nd.size / 2;
        c0[a] = box.lo[a] < mid ? 0 : 1;
        c1[a] = box.hi[a] > mid ? 1 : 0;
    }
    for (int z = c0[2]; z <= c1[2]; ++z)
        for (int y = c0[1]; y <= c1[1]; ++y)
            for (int x = c0[0]; x <= c1[0]; ++x) {
                const int32_t child = nd.firstChild + (x | (y << 1) | (z << 2));
                const Node& ch = mNodes[size_t(child)];
                if (ch.isLeaf()) out.push_back(ch.leaf); // overlaps: the box meets this octant
                else overlapRecurse(child, box, out);
            }
}

void TLattice::appendCellsOverlapping(const IntBox& box, std::vector<int32_t>& out) const
{
    Coord r0, r1;
    for (int a = 0; a < 3; ++a) {
        const int64_t lo = std::max<int64_t>(0, (int64_t(box.lo[a]) - mOrigin[a]) / mRootSize - 1);
        const int64_t hi = std::min<int64_t>(mRootCounts[a] - 1,
                                             (int64_t(box.hi[a]) - mOrigin[a]) / mRootSize);
        if (hi < lo) return;
        r0[a] = int32_t(lo);
        r1[a] = int32_t(hi);
    }
    for (int32_t k = r0[2]; k <= r1[2]; ++k)
        for (int32_t j = r0[1]; j <= r1[1]; ++j)
            for (int32_t i = r0[0]; i <= r1[0]; ++i) overlapRecurse(rootIndex(Coord(i, j, k)), box, out);
}

std::vector<int32_t> TLattice::cellsOverlapping(const IntBox& box) const
{
    std::vector<int32_t> out;
    appendCellsOverlapping(box, out);
    std::sort(out.begin(), out.end());
    return out;
}

IntKnots TLattice::inferKnots(const Coord& pos, const std::array<int8_t, 3>& phantom, int axis) const
{
    const IntBox dom = domain();

    // Walk the line through pos along +-axis; return the first `count` knots (faces met).
    auto walk = [&](int sgn, int count, int32_t* out) {
        int32_t t = pos[axis];
        const int32_t bound = sgn > 0 ? dom.hi[axis] : dom.lo[axis];
        for (int k = 0; k < count; ++k) {
            if (t == bound) { out[k] = bound; continue; } // clamped end: repeat the boundary
            int32_t next = bound;
            Coord p = pos;
            p[axis] = t;
            int32_t leaves[4];
            leavesAround(p, axis, sgn, leaves);
            for (int q = 0; q < 4; ++q) {
                const int32_t n = leaves[q];
                if (n < 0) continue;
                const Node& nd = mNodes[size_t(n)];
                const int32_t face = sgn > 0 ? nd.origin[axis] + nd.size : nd.origin[axis];
                next = sgn > 0 ? std::min(next, face) : std::max(next, face);
            }
            out[k] = t = next;
        }
    };
    IntKnots k;
    if (phantom[axis] < 0) {
        int32_t up;
        walk(+1, 1, &up);
        k = {dom.lo[axis], dom.lo[axis], dom.lo[axis], dom.lo[axis], up};
    } else if (phantom[axis] > 0) {
        int32_t down;
        walk(-1, 1, &down);
        k = {down, dom.hi[axis], dom.hi[axis], dom.hi[axis], dom.hi[axis]};
    } else {
        int32_t up[2], down[2];
        walk(+1, 2, up);
        walk(-1, 2, down);
        k = {down[1], down[0], pos[axis], up[0], up[1]};
    }
    return k;
}

void TLattice::leavesAroundVertex(const Coord& p, int32_t out[8]) const
{
    // out[q] = leafNodeAt(p, dir) with dir[a] = +1 where bit a of q is set. The eight share
    // their path from the root until p lies on a splitting plane: descend once per group of
    // octants that still share a node, and split the group there.
    int32_t root[8];
    for (int q = 0; q < 8; ++q) {
        root[q] = rootToward(p, {{(q & 1) ? 1 : -1, (q & 2) ? 1 : -1, (q & 4) ? 1 : -1}});
        out[q] = -1;
    }
    struct Group { int32_t node; uint8_t mask; };
    Group stack[16];
    int top = 0;
    uint8_t done = 0;
    for (int q = 0; q < 8; ++q) {
        if (root[q] < 0 || ((done >> q) & 1)) continue;
        uint8_t mask = 0;
        for (int r = q; r < 8; ++r)
            if (root[r] == root[q]) mask |= uint8_t(1u << r);
        done |= mask;
        stack[top++] = {root[q], mask};
    }
    while (top > 0) {
        Group g = stack[--top];
        for (;;) {
            const Node& nd = mNodes[size_t(g.node)];
            if (nd.isLeaf()) {
                for (int q = 0; q < 8; ++q)
                    if ((g.mask >> q) & 1) out[q] = g.node;
                break;
            }
            const int32_t half = nd.size / 2;
            int base = 0, tie = 0;
            for (int a = 0; a < 3; ++a) {
                const int32_t mid = nd.origin[a] + half;
                if (p[a] > mid) base |= 1 << a;
                else if (p[a] == mid) tie |= 1 << a; // the + octants go up, the - ones down
            }
            if (!tie) {
                g.node = nd.firstChild + base;
                continue;
            }
            // Split by the octants' signs on the tie axes; continue with one, stack the rest.
            uint8_t sub[8] = {0, 0, 0, 0, 0, 0, 0, 0};
            for (int q = 0; q < 8; ++q)
                if ((g.mask >> q) & 1) sub[q & tie] |= uint8_t(1u << q);
            int first = -1;
            for (int v = 0; v < 8; ++v) {
                if (!sub[v]) continue;
                if (first < 0) first = v;
                else stack[top++] = {nd.firstChild + (base | v), sub[v]};
            }
            g = {nd.firstChild + (base | first), sub[first]};
        }
    }
}

std::vector<uint64_t, DefaultInitAllocator<uint64_t>> TLattice::vertexKeys() const
{
    auto key = [this](const Coord& p) {
        return (uint64_t(p[0] - mOrigin[0]) << (2 * kKeyBits)) |
               (uint64_t(p[1] - mOrigin[1]) << kKeyBits) | uint64_t(p[2] - mOrigin[2]);
    };
    // The corners of each run of leaves (octree order: a compact region, whose leaves share
    // most corners), sorted and made unique per run in cache; then the runs' keys together.
    constexpr size_t kLeafRun = 4096;
    const size_t nruns = (mLeaves.size() + kLeafRun - 1) / kLeafRun;
    std::vector<std::vector<uint64_t>> runKeys(nruns);
    util::forRange(nruns, true, 1, [&](size_t b, size_t e) {
        // Open-addressing set of the run's keys (at most half full; keys < 2^63, so all ones
        // marks an empty slot): each corner once, sorted afterwards.
        constexpr size_t kSlots = size_t(1) << 16;
        static_assert(kSlots >= 2 * 8 * kLeafRun, "set at most half full");
        constexpr uint64_t kEmpty = ~uint64_t(0);
        auto slotOf = [](uint64_t v) { return size_t((v * 0x9E3779B97F4A7C15ull) >> 48); };
        std::vector<uint64_t> set(kSlots, kEmpty);
        for (size_t r = b; r < e; ++r) {
            std::vector<uint64_t>& k = runKeys[r];
            const size_t l0 = r * kLeafRun, l1 = std::min(mLeaves.size(), l0 + kLeafRun);
            k.clear();
            for (size_t l = l0; l < l1; ++l) {
                const Node& nd = mNodes[size_t(mLeaves[l])];
                for (int c = 0; c < 8; ++c) {
                    const uint64_t v = key(nd.origin + Coord((c & 1) ? nd.size : 0, (c & 2) ? nd.size : 0,
                                                             (c & 4) ? nd.size : 0));
                    size_t h = slotOf(v);
                    while (set[h] != kEmpty && set[h] != v) h = (h + 1) & (kSlots - 1);
                    if (set[h] == kEmpty) {
                        set[h] = v;
                        k.push_back(v);
                    }
                }
            }
            for (uint64_t v : k) { // empty the set again
                size_t h = slotOf(v);
                while (set[h] != v) h = (h + 1) & (kSlots - 1);
                set[h] = kEmpty;
            }
            std::sort(k.begin(), k.end());
            k.shrink_to_fit(); // the runs and their concatenation are the read's peak memory
        }
    });
    std::vector<size_t> runAt(nruns + 1, 0);
    for (size_t r = 0; r < nruns; ++r) runAt[r + 1] = runAt[r] + runKeys[r].size();
    std::vector<uint64_t, DefaultInitAllocator<uint64_t>> vertexKeys(runAt[nruns]); // all written
    util::forRange(nruns, true, 1, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r) {
            std::copy(runKeys[r].begin(), runKeys[r].end(), vertexKeys.begin() + ptrdiff_t(runAt[r]));
            std::vector<uint64_t>().swap(runKeys[r]);
        }
    });
    tbb::parallel_sort(vertexKeys.begin(), vertexKeys.end()); // integers: same result as std::sort
    vertexKeys.erase(std::unique(vertexKeys.begin(), vertexKeys.end()), vertexKeys.end());

    return vertexKeys;
}

void TLattice::buildAnchors(bool keysOnly)
{
    anchorsFromVertices(keysOnly, vertexKeys());
}

void TLattice::anchorsFromVertices(bool keysOnly, const std::vector<uint64_t, DefaultInitAllocator<uint64_t>>& vertexKeys)
{
    const IntBox dom = domain();
    const uint64_t mask = (uint64_t(1) << kKeyBits) - 1;
    // The anchors of vertex vk: the vertex, plus phantom copies on the boundary faces, in
    // ascending phantom code (codes ascend with (p0, p1, p2) in this order, so keys stay sorted).
    auto anchorsOf = [&](uint64_t vk, Coord& pos, std::array<std::array<int8_t, 3>, 8>& phs) {
        pos = Coord(mOrigin[0] + int32_t(vk >> (2 * kKeyBits)), mOrigin[1] + int32_t((vk >> kKeyBits) & mask),
                    mOrigin[2] + int32_t(vk & mask));
        // Phantom options per axis: 0, plus -1/+1 where the vertex is on that boundary.
        std::array<std::array<int8_t, 2>, 3> opts;
        std::array<int, 3> nopt;
        for (int a = 0; a < 3; ++a) {
            opts[a][0] = 0;
            nopt[a] = 1;
            if (pos[a] == dom.lo[a]) opts[a][nopt[a]++] = -1;
            else if (pos[a] == dom.hi[a]) opts[a][nopt[a]++] = 1;
        }
        int nph = 0;
        for (int i = 0; i < nopt[0]; ++i)
            for (int j = 0; j < nopt[1]; ++j)
                for (int k = 0; k < nopt[2]; ++k) phs[size_t(nph++)] = {opts[0][i], opts[1][j], opts[2][k]};
        for (int q = 1; q < nph; ++q) // insertion sort of at most eight distinct codes
            for (int r = q; r > 0 && phantomCode(phs[size_t(r)]) < phantomCode(phs[size_t(r - 1)]); --r)
                std::swap(phs[size_t(r)], phs[size_t(r - 1)]);
        return nph;
    };
    const size_t nv = vertexKeys.size();
    // Knots per anchor, each on its own from a few leaf lookups.
    std::unique_ptr<LeafLocator> locator;
    if (!keysOnly) locator.reset(new LeafLocator(*this));
    // Two passes over fixed vertex ranges: anchor counts, then each range fills its slots.
    constexpr size_t kRange = 65536;
    const size_t nr = (nv + kRange - 1) / kRange;
    std::vector<size_t> rangeStart(nr + 1, 0);
    util::forRange(nr, true, 1, [&](size_t b, size_t e) {
        Coord pos;
        std::array<std::array<int8_t, 3>, 8> phs;
        for (size_t r = b; r < e; ++r)
            for (size_t v = r * kRange; v < std::min(nv, (r + 1) * kRange); ++v)
                rangeStart[r + 1] += size_t(anchorsOf(vertexKeys[v], pos, phs));
    });
    for (size_t r = 0; r < nr; ++r) rangeStart[r + 1] += rangeStart[r];
    std::vector<Anchor>().swap(mAnchors);
    std::vector<IntBox>().swap(mSupports);
    mAnchorKeys.clear();
    mAnchorKeys.resize(rangeStart[nr]);
    if (!keysOnly) {
        mAnchors.resize(rangeStart[nr]);
        mSupports.resize(rangeStart[nr]); // all written below
    }
    util::forRange(nr, true, 1, [&](size_t b, size_t e) {
        Coord pos;
        std::array<std::array<int8_t, 3>, 8> phs;
        for (size_t r = b; r < e; ++r) {
            size_t out = rangeStart[r];
            for (size_t v = r * kRange; v < std::min(nv, (r + 1) * kRange); ++v) {
                const int nph = anchorsOf(vertexKeys[v], pos, phs);
                if (keysOnly) {
                    for (int q = 0; q < nph; ++q, ++out)
                        mAnchorKeys[out] = (vertexKeys[v] << 5) | uint64_t(phantomCode(phs[size_t(q)]));
                    continue;
                }
                for (int q = 0; q < nph; ++q, ++out) {
                    Anchor& an = mAnchors[out];
                    an.position = pos;
                    an.phantom = phs[size_t(q)];
                    mAnchorKeys[out] = (vertexKeys[v] << 5) | uint64_t(phantomCode(phs[size_t(q)]));
                    locator->knots(pos, an.phantom, an.knots);
                    mSupports[out] = {an.supportMin(), an.supportMax()};
                }
            }
        }
    });
}

template <class ForEachLeaf>
void LeafLocator::buildMaps(int32_t R, const ForEachLeaf& forEachLeaf, bool threaded)
{
    const size_t rc[3] = {size_t(mRootCounts[0]), size_t(mRootCounts[1]), size_t(mRootCounts[2])};
    const size_t nroot = rc[0] * rc[1] * rc[2], vol = size_t(R) * size_t(R) * size_t(R);
    mRootAt.assign(nroot, -1);
    auto latticeRoot = [&](size_t i) { // our root i (z fastest) as the lattice's index (x fastest)
        const size_t z = i % rc[2], y = (i / rc[2]) % rc[1], x = i / (rc[2] * rc[1]);
        return (z * rc[1] + y) * rc[0] + x;
    };
    // Per root, the sizes of its leaves: one (no map) or several.
    util::forRange(nroot, threaded, 64, [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i) {
            int32_t lo = 31, hi = 0;
            forEachLeaf(latticeRoot(i), [&](const Coord&, int32_t, int32_t lg) {
                lo = std::min(lo, lg);
                hi = std::max(hi, lg);
            });
            mRootAt[i] = lo == hi ? -1 - lo : 0;
        }
    });
    int32_t at = 0;
    for (size_t i = 0; i < nroot; ++i)
        if (mRootAt[i] >= 0) mRootAt[i] = at++;
    mOneAround.assign(nroot, 0);
    util::forRange(nroot, threaded, 256, [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i) {
            const int32_t c[3] = {int32_t(i / (rc[2] * rc[1])), int32_t((i / rc[2]) % rc[1]), int32_t(i % rc[2])};
            const int32_t lg = mRootAt[i] < 0 ? -1 - mRootAt[i] : -1;
            bool same = lg >= 0;
            for (int dx = -1; dx <= 1 && same; ++dx)
                for (int dy = -1; dy <= 1 && same; ++dy)
                    for (int dz = -1; dz <= 1 && same; ++dz) {
                        const int32_t x = c[0] + dx, y = c[1] + dy, z = c[2] + dz;
                        if (x < 0 || y < 0 || z < 0 || x >= int32_t(rc[0]) || y >= int32_t(rc[1]) || z >= int32_t(rc[2]))
                            continue;
                        same = mRootAt[(size_t(x) * rc[1] + size_t(y)) * rc[2] + size_t(z)] == -1 - lg;
                    }
            mOneAround[i] = same ? uint8_t(lg + 1) : 0;
        }
    });
    mLevels.resize(size_t(at) * vol);
    util::forRange(nroot, threaded, 16, [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i) {
            if (mRootAt[i] < 0) continue;
            uint8_t* map = mLevels.data() + size_t(mRootAt[i]) * vol;
            forEachLeaf(latticeRoot(i), [&](const Coord& o, int32_t size, int32_t lg) {
                for (int32_t x = o[0]; x < o[0] + size; ++x)
                    for (int32_t y = o[1]; y < o[1] + size; ++y)
                        std::memset(map + (size_t(x) * size_t(R) + size_t(y)) * size_t(R) + size_t(o[2]), lg,
                                    size_t(size));
            });
        }
    });
}

LeafLocator::LeafLocator(const TLattice& lat, bool threaded)
    : mLattice(&lat), mOrigin(lat.origin()), mRootCounts(lat.rootCounts()), mDomain(lat.domain())
{
    const int32_t R = lat.rootSize();
    while ((int32_t(1) << mLog2Root) < R) ++mLog2Root;
    mMapped = R <= kMaxMappedRoot;
    if (!mMapped) return;
    const std::vector<Node>& nodes = lat.nodes();
    // fn(leaf origin relative to the root's, edge, log2 of it) for every leaf under root node r.
    auto forEachLeaf = [&](size_t r, const auto& fn) {
        const Coord ro = nodes[r].origin;
        std::vector<int32_t> stack(1, int32_t(r));
        while (!stack.empty()) {
            const Node& nd = nodes[size_t(stack.back())];
            stack.pop_back();
            if (!nd.isLeaf()) {
                for (int c = 0; c < 8; ++c) stack.push_back(nd.firstChild + c);
                continue;
            }
            fn(nd.origin - ro, nd.size, 31 - __builtin_clz(uint32_t(nd.size)));
        }
    };
    buildMaps(R, forEachLeaf, threaded);
}

LeafLocator::LeafLocator(const TLattice& shell, const std::vector<bool>& bits, bool threaded)
    : mLattice(nullptr), mOrigin(shell.origin()), mRootCounts(shell.rootCounts()), mDomain(shell.domain())
{
    const int32_t R = shell.rootSize();
    while ((int32_t(1) << mLog2Root) < R) ++mLog2Root;
    mMapped = R <= kMaxMappedRoot;
    if (!mMapped) throw ValueError("LeafLocator: roots of " + std::to_string(R) + " voxels need the octree");
    // The checks of TLattice::setStructureBits, and each root's run of the pre-order bits (a
    // split bit is followed by its eight children's subtrees): a walk of edges alone.
    const size_t nroot = size_t(shell.rootCount());
    const size_t ones = size_t(std::count(bits.begin(), bits.end(), true));
    if (bits.size() != nroot + 8 * ones)
        throw ValueError("lattice structure has " + std::to_string(bits.size()) + " bits for " +
                         std::to_string(nroot + 8 * ones) + " nodes");
    std::vector<size_t> bitAt(nroot + 1);
    {
        std::vector<int32_t> stack;
        size_t pos = 0;
        for (size_t r = 0; r < nroot; ++r) {
            bitAt[r] = pos;
            stack.assign(1, R);
            while (!stack.empty()) {
                const int32_t size = stack.back();
                stack.pop_back();
                if (pos >= bits.size()) throw ValueError("lattice structure bits end early");
                if (!bits[pos++]) continue;
                if (size < 2) throw ValueError("lattice structure splits a one-voxel cell");
                stack.insert(stack.end(), 8, size / 2);
            }
        }
        if (pos != bits.size()) throw ValueError("lattice structure has trailing bits");
        bitAt[nroot] = pos;
    }
    // Leaves in the order of the octree's: a split's children by their index c (x the low bit).
    struct Pending {
        Coord o;
        int32_t size;
    };
    auto forEachLeaf = [&](size_t r, const auto& fn) {
        std::vector<Pending> todo(1, Pending{Coord(0), R});
        size_t pos = bitAt[r];
        while (!todo.empty()) {
            const Pending nd = todo.back();
            todo.pop_back();
            if (!bits[pos++]) {
                fn(nd.o, nd.size, 31 - __builtin_clz(uint32_t(nd.size)));
                continue;
            }
            const int32_t half = nd.size / 2;
            for (int c = 7; c >= 0; --c)
                todo.push_back(Pending{nd.o + Coord((c & 1) ? half : 0, (c & 2) ? half : 0, (c & 4) ? half : 0), half});
        }
    };
    buildMaps(R, forEachLeaf, threaded);
}

void LeafLocator::vertexKeys(std::vector<uint64_t, DefaultInitAllocator<uint64_t>>& out, bool threaded) const
{
    if (!mMapped) throw ValueError("LeafLocator::vertexKeys: the locator has no leaf map (root size above " +
                                   std::to_string(kMaxMappedRoot) + ")");
    const int L = mLog2Root;
    const int32_t R = int32_t(1) << L, m = R - 1;
    const int32_t e[3] = {mDomain.hi[0] - mDomain.lo[0], mDomain.hi[1] - mDomain.lo[1], mDomain.hi[2] - mDomain.lo[2]};
    const size_t rc[3] = {size_t(mRootCounts[0]), size_t(mRootCounts[1]), size_t(mRootCounts[2])};
    const std::vector<uint8_t>& one = mOneAround; // a root of one leaf edge around: its grid
    const size_t ny = size_t(e[1]), nz = size_t(e[2]);
    // The log2 leaf edges of voxel plane xv (y-major), root by root.
    auto slice = [&](int32_t xv, std::vector<uint8_t>& buf) {
        buf.resize(ny * nz);
        const size_t rx = size_t(xv >> L);
        for (size_t ry = 0; ry < rc[1]; ++ry)
            for (size_t rz = 0; rz < rc[2]; ++rz) {
                const int32_t at = mRootAt[(rx * rc[1] + ry) * rc[2] + rz];
                uint8_t* dst = buf.data() + ry * size_t(R) * nz + rz * size_t(R);
                if (at < 0) {
                    for (int32_t y = 0; y < R; ++y) std::memset(dst + size_t(y) * nz, -1 - at, size_t(R));
                    continue;
                }
                const uint8_t* map = mLevels.data() + (size_t(at) << (3 * L)) + (size_t(xv & m) << (2 * L));
                for (int32_t y = 0; y < R; ++y) std::memcpy(dst + size_t(y) * nz, map + (size_t(y) << L), size_t(R));
            }
    };
    // Planes x in fixed runs (the same keys for any thread count), each run's keys apart.
    constexpr int32_t kRun = 8;
    const size_t nruns = size_t(e[0] + 1 + kRun - 1) / kRun;
    std::vector<std::vector<uint64_t>> runKeys(nruns);
    constexpr int kb = TLattice::kAnchorKeyBits;
    util::forRange(nruns, threaded, 1, [&](size_t b, size_t en) {
        std::vector<uint8_t> lo, hi, mins(ny * nz), row(nz);
        for (size_t r = b; r < en; ++r) {
            std::vector<uint64_t>& keys = runKeys[r];
            const int32_t x0 = int32_t(r) * kRun, x1 = std::min(x0 + kRun, e[0] + 1);
            if (x0 > 0) slice(x0 - 1, hi);
            for (int32_t x = x0; x < x1; ++x) {
                lo.swap(hi); // voxel plane x - 1 (when x > 0)
                if (x < e[0]) slice(x, hi);
                // Smallest edge of the two voxel planes around point plane x, per voxel column.
                const uint8_t* a = x > 0 ? lo.data() : hi.data();
                const uint8_t* c = x < e[0] ? hi.data() : lo.data();
                for (size_t i = 0; i < ny * nz; ++i) mins[i] = std::min(a[i], c[i]);
                const size_t rx = size_t(std::min(x >> L, int32_t(rc[0]) - 1));
                for (int32_t y = 0; y <= e[1]; ++y) {
                    const size_t ry = size_t(std::min(y >> L, int32_t(rc[1]) - 1));
                    const uint64_t base = (uint64_t(x) << (2 * kb)) | (uint64_t(y) << kb);
                    bool rowReady = false;
                    for (size_t rz = 0; rz < rc[2]; ++rz) {
                        // The points of root column rz: z in [rz R, rz R + R), and the upper face.
                        const int32_t z0 = int32_t(rz) * R, z1 = rz + 1 == rc[2] ? e[2] + 1 : z0 + R;
                        if (const uint8_t f = one[(rx * rc[1] + ry) * rc[2] + rz]) {
                            const int32_t s = int32_t(1) << (f - 1);
                            if (((x | y) & (s - 1)) != 0) continue;
                            for (int32_t z = z0; z < z1; z += s) keys.push_back(base | uint64_t(z));
                            continue;
                        }
                        if (!rowReady) { // smallest edge of the four voxel columns around (y, z), over z voxels
                            const uint8_t* m0 = mins.data() + size_t(y > 0 ? y - 1 : y) * nz;
                            const uint8_t* m1 = mins.data() + size_t(y < e[1] ? y : y - 1) * nz;
                            for (size_t i = 0; i < nz; ++i) row[i] = std::min(m0[i], m1[i]);
                            rowReady = true;
                        }
                        for (int32_t z = z0; z < z1; ++z) {
                            const uint8_t lv = std::min(row[size_t(z > 0 ? z - 1 : z)], row[size_t(z < e[2] ? z : z - 1)]);
                            if (((x | y | z) & ((int32_t(1) << lv) - 1)) == 0) keys.push_back(base | uint64_t(z));
                        }
                    }
                }
            }
            keys.shrink_to_fit();
        }
    });
    size_t total = 0;
    for (const auto& k : runKeys) total += k.size();
    out.resize(total);
    size_t at = 0;
    for (auto& k : runKeys) {
        std::copy(k.begin(), k.end(), out.begin() + ptrdiff_t(at));
        at += k.size();
        std::vector<uint64_t>().swap(k);
    }
}

void LeafLocator::descend(const Coord& v, Coord& lo, int32_t& size) const
{
    const std::vector<Node>& nodes = mLattice->nodes();
    const int32_t R = mLattice->rootSize();
    size_t n = size_t((((v[2] - mOrigin[2]) / R) * mRootCounts[1] + (v[1] - mOrigin[1]) / R) * mRootCounts[0] +
                      (v[0] - mOrigin[0]) / R);
    while (!nodes[n].isLeaf()) { // the voxel [v, v + 1) lies in one child of every node
        const Node& nd = nodes[n];
        const int32_t half = nd.size / 2;
        int c = 0;
        for (int a = 0; a < 3; ++a)
            if (v[a] >= nd.origin[a] + half) c |= 1 << a;
        n = size_t(nd.firstChild + c);
    }
    lo = nodes[n].origin;
    size = nodes[n].size;
}

int32_t LeafLocator::step(const Coord& p, int axis, int sgn) const
{
    switch (axis) {
    case 0: return stepAlong<0>(p, sgn);
    case 1: return stepAlong<1>(p, sgn);
    default: return stepAlong<2>(p, sgn);
    }
}

template <int A> int32_t LeafLocator::stepAlong(const Coord& p, int sgn) const
{
    // The axis is a constant: the voxel's coordinates stay in registers (an array filled one
    // variable axis at a time and read back whole stalls on store forwarding).
    constexpr int B = (A + 1) % 3, C = (A + 2) % 3;
    const int32_t bound = sgn > 0 ? mDomain.hi[A] : mDomain.lo[A];
    if (p[A] == bound) return bound; // clamped end: the boundary repeats
    int32_t next = bound;
    const int32_t va = (sgn > 0 ? p[A] : p[A] - 1) - mOrigin[A];
    const int32_t eb = mDomain.hi[B] - mDomain.lo[B], ec = mDomain.hi[C] - mDomain.lo[C];
    for (int q = 0; q < 4; ++q) { // the voxels on the sgn side of p around the line
        int32_t v[3];
        v[A] = va;
        v[B] = p[B] - mOrigin[B] - ((q & 1) ? 0 : 1);
        v[C] = p[C] - mOrigin[C] - ((q & 2) ? 0 : 1);
        if (v[B] < 0 || v[B] >= eb || v[C] < 0 || v[C] >= ec) continue;
        int32_t lo, size;
        if (mMapped) {
            size = int32_t(1) << log2Edge(v);
            lo = mOrigin[A] + (va & ~(size - 1));
        } else {
            Coord lc;
            descend(Coord(mOrigin[0] + v[0], mOrigin[1] + v[1], mOrigin[2] + v[2]), lc, size);
            lo = lc[A];
        }
        next = sgn > 0 ? std::min(next, lo + size) : std::max(next, lo);
    }
    return next;
}

void LeafLocator::vertexKnots(const Coord& pos, std::array<IntKnots, 3>& out) const
{
    if (uniformKnots(pos, out)) return;
    // The eight voxels around the vertex give its first knot on each side of every axis (the
    // four leaves along the line on that side); the second step starts where the first ended.
    int32_t lo[8][3], size[8];
    bool in[8];
    for (int q = 0; q < 8; ++q) {
        int32_t v[3];
        in[q] = true;
        for (int a = 0; a < 3; ++a) {
            v[a] = pos[a] - mOrigin[a] - (((q >> a) & 1) ? 0 : 1);
            in[q] = in[q] && v[a] >= 0 && v[a] < mDomain.hi[a] - mDomain.lo[a];
        }
        if (!in[q]) continue;
        if (mMapped) {
            size[q] = int32_t(1) << log2Edge(v);
            for (int a = 0; a < 3; ++a) lo[q][a] = mOrigin[a] + (v[a] & ~(size[q] - 1));
        } else {
            Coord lc;
            descend(Coord(mOrigin[0] + v[0], mOrigin[1] + v[1], mOrigin[2] + v[2]), lc, size[q]);
            for (int a = 0; a < 3; ++a) lo[q][a] = lc[a];
        }
    }
    for (int a = 0; a < 3; ++a) {
        int32_t first[2];
        for (int up = 0; up < 2; ++up) {
            const int32_t bound = up ? mDomain.hi[a] : mDomain.lo[a];
            int32_t next = bound;
            if (pos[a] != bound)
                for (int q = 0; q < 8; ++q) {
                    if (((q >> a) & 1) != up || !in[q]) continue;
                    next = up ? std::min(next, lo[q][a] + size[q]) : std::max(next, lo[q][a]);
                }
            first[up] = next;
        }
        Coord p = pos;
        p[a] = first[0];
        const int32_t down2 = step(p, a, -1);
        p[a] = first[1];
        const int32_t up2 = step(p, a, +1);
        out[size_t(a)] = {down2, first[0], pos[a], first[1], up2};
    }
}

void LeafLocator::knots(const Coord& pos, const std::array<int8_t, 3>& phantom, std::array<IntKnots, 3>& out) const
{
    vertexKnots(pos, out);
    for (int a = 0; a < 3; ++a) {
        const IntKnots k = out[size_t(a)];
        const int32_t lo = mDomain.lo[a], hi = mDomain.hi[a];
        if (phantom[size_t(a)] < 0) out[size_t(a)] = {lo, lo, lo, lo, k[3]};
        else if (phantom[size_t(a)] > 0) out[size_t(a)] = {k[1], hi, hi, hi, hi};
    }
}

int64_t TLattice::findAnchor(const Coord& p, const std::array<int8_t, 3>& phantom) const
{
    const IntBox dom = domain();
    for (int a = 0; a < 3; ++a)
        if (p[a] < dom.lo[a] || p[a] > dom.hi[a]) return -1;
    const uint64_t vk = (uint64_t(p[0] - mOrigin[0]) << (2 * kKeyBits)) |
                        (uint64_t(p[1] - mOrigin[1]) << kKeyBits) | uint64_t(p[2] - mOrigin[2]);
    const uint64_t k = (vk << 5) | uint64_t(phantomCode(phantom));
    auto it = std::lower_bound(mAnchorKeys.begin(), mAnchorKeys.end(), k);
    if (it == mAnchorKeys.end() || *it != k) return -1;
    return int64_t(it - mAnchorKeys.begin());
}

int64_t TLattice::findAnchorNear(const Coord& p, size_t& hint) const
{
    const IntBox dom = domain();
    const size_t n = mAnchorKeys.size();
    hint = std::min(hint, n ? n - 1 : 0);
    for (int a = 0; a < 3; ++a)
        if (p[a] < dom.lo[a] || p[a] > dom.hi[a] || n == 0) return -1;
    const uint64_t vk = (uint64_t(p[0] - mOrigin[0]) << (2 * kKeyBits)) |
                        (uint64_t(p[1] - mOrigin[1]) << kKeyBits) | uint64_t(p[2] - mOrigin[2]);
    const uint64_t k = (vk << 5) | uint64_t(phantomCode({{0, 0, 0}}));
    const uint64_t* keys = mAnchorKeys.data();
    const size_t i = hint;
    // Most runs of queries move by a few keys: look there first, then gallop.
    if (keys[i] == k) return int64_t(i);
    if (keys[i] < k && i + 4 < n && keys[i + 4] >= k) {
        size_t j = i + 1;
        while (keys[j] < k) ++j;
        hint = j;
        return keys[j] == k ? int64_t(j) : -1;
    }
    size_t lo, hi; // the first key >= k lies in [lo, hi)
    if (keys[i] < k) {
        lo = i + 1;
        for (size_t step = 1;; step <<= 1) {
            const size_t j = i + step;
            if (j >= n) {
                hi = n;
                break;
            }
            if (keys[j] >= k) {
                hi = j + 1;
                break;
            }
            lo = j + 1;
        }
    } else {
        hi = i + 1;
        for (size_t step = 1;; step <<= 1) {
            if (step > i) {
                lo = 0;
                break;
            }
            const size_t j = i - step;
            if (keys[j] < k) {
                lo = j + 1;
                break;
            }
            hi = j + 1;
        }
    }
    const size_t at = size_t(std::lower_bound(keys + lo, keys + hi, k) - keys);
    hint = std::min(at, n - 1);
    return at < n && keys[at] == k ? int64_t(at) : -1;
}

std::vector<int32_t> TLattice::cellsInSupport(size_t a) const
{
    const Anchor& an = mAnchors[a];
    return cellsOverlapping({an.supportMin(), an.supportMax()});
}

std::vector<uint32_t> TLattice::elementsInSupport(size_t a) const
{
    std::vector<uint32_t> out;
    for (int32_t c : cellsInSupport(a)) {
        const CellElements& ce = mCellElements[size_t(c)];
        const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
        for (size_t e = ce.firstElement; e < ce.firstElement + n; ++e) {
            if (boxesMeet(mSupports[a], mElementBoxes[e])) out.push_back(uint32_t(e));
        }
    }
    return out;
}

Vec3d TLattice::greville(size_t a) const
{
    const Anchor& an = mAnchors[a];
    Vec3d g;
    for (int ax = 0; ax < 3; ++ax)
        g[ax] = (double(an.knots[ax][1]) + an.knots[ax][2] + an.knots[ax][3]) / 3.0;
    return g;
}

void TLattice::buildElements(bool withAnchors)
{
    const size_t ncell = mLeaves.size();
    const size_t na = mAnchors.size();
    const size_t nroot = size_t(rootCount());
    // Leaves are collected root by root: root r's cells are [rootCells[r], rootCells[r + 1]).
    std::vector<size_t>& rootCells = mRootCells;
    rootCells.assign(nroot + 1, ncell);
    for (size_t r = 0; r < nroot; ++r) {
        int32_t n = int32_t(r);
        while (!mNodes[size_t(n)].isLeaf()) n = mNodes[size_t(n)].firstChild;
        rootCells[r] = size_t(mNodes[size_t(n)].leaf);
    }
    // Anchors per root (those whose support meets it), ascending: counts per fixed anchor
    // range, then each range fills its slots (ranges in anchor order).
    constexpr size_t R = 8;
    std::vector<std::vector<uint32_t>> rangeCount(R, std::vector<uint32_t>(nroot, 0));
    util::forRange(R, true, 1, [&](size_t b, size_t e) {
        for (size_t q = b; q < e; ++q)
            for (size_t a = na * q / R; a < na * (q + 1) / R; ++a)
                forEachRootMeeting(mSupports[a], [&](size_t r) { ++rangeCount[q][r]; });
    });
    std::vector<uint64_t>& rootAnchorAt = mRootAnchorAt;
    rootAnchorAt.assign(nroot + 1, 0);
    for (size_t r = 0; r < nroot; ++r) {
        uint64_t n = 0;
        for (size_t q = 0; q < R; ++q) n += rangeCount[q][r];
        rootAnchorAt[r + 1] = rootAnchorAt[r] + n;
    }
    auto& rootAnchors = mRootAnchors;
    rootAnchors.clear();
    rootAnchors.resize(rootAnchorAt[nroot]); // all filled below
    util::forRange(R, true, 1, [&](size_t b, size_t e) {
        std::vector<uint64_t> fill(nroot);
        for (size_t q = b; q < e; ++q) {
            for (size_t r = 0; r < nroot; ++r) { // after the earlier ranges' anchors
                uint64_t o = rootAnchorAt[r];
                for (size_t k = 0; k < q; ++k) o += rangeCount[k][r];
                fill[r] = o;
            }
            for (size_t a = na * q / R; a < na * (q + 1) / R; ++a)
                forEachRootMeeting(mSupports[a], [&](size_t r) { rootAnchors[fill[r]++] = uint32_t(a); });
        }
    });
    std::vector<std::vector<uint32_t>>().swap(rangeCount);

    if (!withAnchors) { // cells only: each cell's elements are made on demand (cellCuts)
        mRootLists = std::make_shared<RootListCache>(nroot);
        mCellElements.clear();
        mCellElements.shrink_to_fit();
        mBreaks.clear();
        mBreaks.shrink_to_fit();
        mElementBoxes.clear();
        mElementBoxes.shrink_to_fit();
        mElemAnchors.clear();
        mElemAnchors.shrink_to_fit();
        mElemAnchorOffsets.clear();
        mElemAnchorOffsets.shrink_to_fit();
        mCellAnchorsOnly = true;
        return;
    }

    // Chunks of consecutive roots (at least kChunk cells each, fixed by the lattice: the
    // result does not depend on the thread count). Per root, in cache: the cells each of its
    // anchors' supports meets, transposed into the cells' anchor lists (ascending), then each
    // cell's elements.
    struct Chunk {
        size_t root0 = 0, root1 = 0;
        std::vector<CellElements> cells;
        std::vector<int32_t> breaks;
        std::vector<IntBox> boxes;
        std::vector<uint32_t> anchors;       // per element (withAnchors only)
        std::vector<uint64_t> anchorCounts;  // per element (withAnchors only)
    };
    constexpr size_t kChunk = 512;
    std::vector<Chunk> chunks;
    for (size_t r = 0; r < nroot;) {
        Chunk ch;
        ch.root0 = r;
        while (r < nroot && rootCells[r] - rootCells[ch.root0] < kChunk) ++r;
        ch.root1 = r;
        chunks.push_back(std::move(ch));
    }
    util::forRange(chunks.size(), true, 1, [&](size_t b, size_t e) {
        ListScratch scratch;
        std::vector<uint32_t> local; // the root's cell lists (CSR)
        std::vector<uint64_t> offset;
        std::array<std::vector<int32_t>, 3> cuts; // reused from cell to cell
        for (size_t ci = b; ci < e; ++ci) {
            Chunk& ch = chunks[ci];
            const size_t c0 = rootCells[ch.root0], c1 = rootCells[ch.root1];
            ch.cells.reserve(c1 - c0);
            ch.boxes.reserve(c1 - c0);
            ch.anchorCounts.reserve(c1 - c0);
            for (size_t r = ch.root0; r < ch.root1; ++r) {
                const size_t base = rootCells[r], nc = rootCells[r + 1] - base;
                rootCellLists(r, scratch, offset, local);
                for (size_t lc = 0; lc < nc; ++lc) {
                    const size_t c = base + lc;
                    const IntBox cb = mNodes[size_t(mLeaves[c])].box();
                    const uint32_t* abeg = local.data() + offset[lc];
                    const uint32_t* aend = local.data() + offset[lc + 1];
                    cutsOf(cb, abeg, aend, cuts);
                    CellElements ce;
                    ce.firstElement = uint32_t(ch.boxes.size()); // chunk-relative for now
                    ce.firstBreak = uint32_t(ch.breaks.size());
                    for (int ax = 0; ax < 3; ++ax) {
                        if (cuts[ax].size() - 1 > 255)
                            throw ValueError("cell at " + str(cb.lo) + " has more than 255 elements per axis");
                        ce.count[ax] = uint8_t(cuts[ax].size() - 1);
                        for (size_t i = 1; i + 1 < cuts[ax].size(); ++i) ch.breaks.push_back(cuts[ax][i]);
                    }
                    ch.cells.push_back(ce);
                    const bool single = cuts[0].size() == 2 && cuts[1].size() == 2 && cuts[2].size() == 2;
                    for (size_t k = 0; k + 1 < cuts[2].size(); ++k)
                        for (size_t j = 0; j + 1 < cuts[1].size(); ++j)
                            for (size_t i = 0; i + 1 < cuts[0].size(); ++i) {
                                IntBox eb{Coord(cuts[0][i], cuts[1][j], cuts[2][k]),
                                          Coord(cuts[0][i + 1], cuts[1][j + 1], cuts[2][k + 1])};
                                ch.boxes.push_back(eb);
                                if (single) { // the element is the cell: every anchor overlapping it
                                    ch.anchors.insert(ch.anchors.end(), abeg, aend);
                                    ch.anchorCounts.push_back(uint64_t(aend - abeg));
                                    continue;
                                }
                                uint64_t n = 0;
                                for (const uint32_t* it = abeg; it != aend; ++it)
                                    if (boxesMeet(mSupports[*it], eb)) {
                                        ch.anchors.push_back(*it);
                                        ++n;
                                    }
                                ch.anchorCounts.push_back(n);
                            }
                }
            }
        }
    });
    mRootLists.reset(); // the root lists stay (rootAnchorsBegin)

    // Concatenate the chunks: offsets by prefix sums, copies in parallel.
    std::vector<size_t> cellAt(chunks.size() + 1, 0), breakAt(chunks.size() + 1, 0), boxAt(chunks.size() + 1, 0),
        anchorAt(chunks.size() + 1, 0);
    for (size_t i = 0; i < chunks.size(); ++i) {
        cellAt[i + 1] = cellAt[i] + chunks[i].cells.size();
        breakAt[i + 1] = breakAt[i] + chunks[i].breaks.size();
        boxAt[i + 1] = boxAt[i] + chunks[i].boxes.size();
        anchorAt[i + 1] = anchorAt[i] + chunks[i].anchors.size();
    }
    mCellElements.assign(cellAt.back(), CellElements());
    mBreaks.assign(breakAt.back(), 0);
    mElementBoxes.assign(boxAt.back(), IntBox());
    mElemAnchors.clear();
    mElemAnchorOffsets.clear();
    mCellAnchorsOnly = false;
    mElemAnchors.resize(anchorAt.back()); // uninitialised: every entry is copied below
    mElemAnchorOffsets.resize(boxAt.back() + 1);
    mElemAnchorOffsets[0] = 0;
    util::forRange(chunks.size(), true, 1, [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i) {
            Chunk& ch = chunks[i];
            for (size_t k = 0; k < ch.cells.size(); ++k) {
                CellElements ce = ch.cells[k];
                ce.firstElement += uint32_t(boxAt[i]);
                ce.firstBreak += uint32_t(breakAt[i]);
                mCellElements[cellAt[i] + k] = ce;
            }
            std::copy(ch.breaks.begin(), ch.breaks.end(), mBreaks.begin() + ptrdiff_t(breakAt[i]));
            std::copy(ch.boxes.begin(), ch.boxes.end(), mElementBoxes.begin() + ptrdiff_t(boxAt[i]));
            std::copy(ch.anchors.begin(), ch.anchors.end(), mElemAnchors.begin() + ptrdiff_t(anchorAt[i]));
            uint64_t o = anchorAt[i];
            for (size_t k = 0; k < ch.anchorCounts.size(); ++k) {
                o += ch.anchorCounts[k];
                mElemAnchorOffsets[boxAt[i] + k + 1] = o;
            }
            Chunk().anchors.swap(ch.anchors);
        }
    });
}

void TLattice::rootCellLists(size_t r, ListScratch& s, std::vector<uint64_t>& offset,
                             std::vector<uint32_t>& anchors) const
{
    // The cells each of the root's anchors' supports meets, transposed into the cells' lists
    // (anchors ascending: lists ascending).
    const size_t base = mRootCells[r], nc = mRootCells[r + 1] - base;
    s.pairCells.clear();
    s.pairAnchor.clear();
    for (uint64_t k = mRootAnchorAt[r]; k < mRootAnchorAt[r + 1]; ++k) {
        s.hit.clear();
        overlapRecurse(int32_t(r), mSupports[mRootAnchors[k]], s.hit);
        for (int32_t c : s.hit) {
            s.pairCells.push_back(c);
            s.pairAnchor.push_back(mRootAnchors[k]);
        }
    }
    s.count.assign(nc, 0);
    for (int32_t c : s.pairCells) ++s.count[size_t(c) - base];
    offset.assign(nc + 1, 0);
    for (size_t c = 0; c < nc; ++c) offset[c + 1] = offset[c] + s.count[c];
    anchors.resize(s.pairCells.size());
    for (size_t c = 0; c < nc; ++c) s.count[c] = 0;
    for (size_t k = 0; k < s.pairCells.size(); ++k) {
        const size_t c = size_t(s.pairCells[k]) - base;
        anchors[offset[c] + s.count[c]++] = s.pairAnchor[k];
    }
}

/// One slot per root, filled once under a lock striped over the roots.
struct TLattice::RootListCache {
    std::vector<std::atomic<const RootLists*>> lists;
    std::array<std::mutex, 64> locks;
    explicit RootListCache(size_t roots) : lists(roots)
    {
        for (auto& p : lists) p.store(nullptr, std::memory_order_relaxed);
    }
    ~RootListCache()
    {
        for (auto& p : lists) delete p.load(std::memory_order_relaxed);
    }
};

const TLattice::RootLists& TLattice::rootLists(size_t root) const
{
    std::atomic<const RootLists*>& slot = mRootLists->lists[root];
    if (const RootLists* p = slot.load(std::memory_order_acquire)) return *p;
    std::lock_guard<std::mutex> lock(mRootLists->locks[root % mRootLists->locks.size()]);
    if (const RootLists* p = slot.load(std::memory_order_acquire)) return *p;
    auto made = std::make_unique<RootLists>();
    static thread_local ListScratch scratch; // kept: its arrays reach their size in a few roots
    rootCellLists(root, scratch, made->offset, made->anchors);
    slot.store(made.get(), std::memory_order_release);
    return *made.release();
}

void TLattice::makeRootCellLists(size_t root, RootCellLists& out) const
{
    if (!mCellAnchorsOnly) throw ValueError("makeRootCellLists needs a lattice built without element anchors");
    static thread_local ListScratch scratch;
    out.root = root;
    out.firstCell = mRootCells[root];
    rootCellLists(root, scratch, out.offset, out.anchors);
}

template <typename Span>
void TLattice::cellCutsFrom(size_t cell, Span&& span, std::array<std::vector<int32_t>, 3>& cuts) const
{
    const IntBox cb = cellBox(cell);
    if (cb.hi[0] - cb.lo[0] == 1) { // never cut: no list needed
        for (int ax = 0; ax < 3; ++ax) cuts[ax].assign({cb.lo[ax], cb.hi[ax]});
        return;
    }
    const std::pair<const uint32_t*, const uint32_t*> s = span();
    cutsOf(cb, s.first, s.second, cuts);
}

std::pair<const uint32_t*, const uint32_t*> TLattice::elementAnchorsFrom(std::pair<const uint32_t*, const uint32_t*> span,
                                                                         const IntBox& eb, bool wholeCell,
                                                                         std::vector<uint32_t>& scratch) const
{
    if (wholeCell) return span;
    scratch.clear();
    for (const uint32_t* it = span.first; it != span.second; ++it)
        if (boxesMeet(mSupports[*it], eb)) scratch.push_back(*it);
    return {scratch.data(), scratch.data() + scratch.size()};
}

void TLattice::cellCuts(size_t cell, const RootCellLists& lists, std::array<std::vector<int32_t>, 3>& cuts) const
{
    cellCutsFrom(cell, [&] { return std::make_pair(lists.begin(cell), lists.end(cell)); }, cuts);
}

std::pair<const uint32_t*, const uint32_t*> TLattice::cellElementAnchors(size_t cell, const IntBox& eb, bool wholeCell,
                                                                         const RootCellLists& lists,
                                                                         std::vector<uint32_t>& scratch) const
{
    return elementAnchorsFrom({lists.begin(cell), lists.end(cell)}, eb, wholeCell, scratch);
}

int32_t TLattice::rootOfCell(size_t cell) const
{
    const Node& nd = mNodes[size_t(mLeaves[cell])];
    Coord rc;
    for (int a = 0; a < 3; ++a) rc[a] = (nd.origin[a] - mOrigin[a]) / mRootSize;
    return rootIndex(rc);
}

std::pair<const uint32_t*, const uint32_t*> TLattice::cellAnchorSpan(size_t cell, size_t root) const
{
    const RootLists& l = rootLists(root);
    const size_t local = cell - mRootCells[root];
    return {l.anchors.data() + l.offset[local], l.anchors.data() + l.offset[local + 1]};
}

const uint32_t* TLattice::cellAnchorsBegin(size_t cell) const
{
    return mCellAnchorsOnly ? cellAnchorSpan(cell, size_t(rootOfCell(cell))).first : nullptr;
}

const uint32_t* TLattice::cellAnchorsEnd(size_t cell) const
{
    return mCellAnchorsOnly ? cellAnchorSpan(cell, size_t(rootOfCell(cell))).second : nullptr;
}

uint32_t TLattice::elementInCell(size_t cell, const Vec3d& p) const
{
    const CellElements& ce = mCellElements[cell];
    const int32_t* br = mBreaks.data() + ce.firstBreak;
    int idx[3];
    for (int ax = 0; ax < 3; ++ax) {
        int i = 0;
        const int nb = ce.count[ax] - 1;
        while (i < nb && p[ax] >= br[i]) ++i;
        idx[ax] = i;
        br += nb;
    }
    return ce.firstElement + uint32_t((idx[2] * ce.count[1] + idx[1]) * ce.count[0] + idx[0]);
}

int64_t TLattice::elementAt(const Vec3d& p) const
{
    const int32_t c = cellAt(p);
    if (c < 0) return -1;
    return elementInCell(size_t(c), p);
}

std::pair<const uint32_t*, const uint32_t*> TLattice::cellElementAnchors(size_t cell, const IntBox& eb, bool wholeCell,
                                                                         std::vector<uint32_t>& scratch) const
{
    // The root from the element's box (which the caller has at hand), not the cell's node.
    return elementAnchorsFrom(cellAnchorSpan(cell, rootIndexAt(eb.lo)), eb, wholeCell, scratch);
}

void TLattice::cutsOf(const IntBox& cb, const uint32_t* abeg, const uint32_t* aend,
                      std::array<std::vector<int32_t>, 3>& cuts) const
{
    cutCell(cb, size_t(aend - abeg), [&](size_t i, int ax) -> const IntKnots& { return mAnchors[abeg[i]].knots[ax]; },
            cuts);
}

void TLattice::cellCuts(size_t cell, std::array<std::vector<int32_t>, 3>& cuts) const
{
    if (mCellAnchorsOnly) {
        cellCutsFrom(cell, [&] { return cellAnchorSpan(cell, size_t(rootOfCell(cell))); }, cuts);
        return;
    }
    const IntBox cb = cellBox(cell);
    const CellElements& ce = mCellElements[cell];
    const int32_t* br = mBreaks.data() + ce.firstBreak;
    for (int ax = 0; ax < 3; ++ax) {
        cuts[ax].clear();
        cuts[ax].push_back(cb.lo[ax]);
        for (int i = 0; i + 1 < ce.count[ax]; ++i) cuts[ax].push_back(*br++);
        cuts[ax].push_back(cb.hi[ax]);
    }
}

std::vector<uint32_t> TLattice::anchorsCovering(const Vec3d& p) const
{
    const int32_t c = cellAt(p);
    if (c < 0) return {};
    if (!mCellAnchorsOnly) {
        const uint32_t e = elementInCell(size_t(c), p);
        return std::vector<uint32_t>(elementAnchorsBegin(e), elementAnchorsEnd(e));
    }
    // The element holding p from the cell's cuts (ties as elementInCell), then its anchors.
    std::array<std::vector<int32_t>, 3> cuts;
    cellCuts(size_t(c), cuts);
    IntBox eb;
    bool whole = true;
    for (int ax = 0; ax < 3; ++ax) {
        const size_t nb = cuts[ax].size() - 2; // breaks inside the cell
        size_t i = 0;
        while (i < nb && p[ax] >= cuts[ax][i + 1]) ++i;
        eb.lo[ax] = cuts[ax][i];
        eb.hi[ax] = cuts[ax][i + 1];
        whole = whole && nb == 0;
    }
    std::vector<uint32_t> scratch;
    const auto r = cellElementAnchors(size_t(c), eb, whole, scratch);
    return std::vector<uint32_t>(r.first, r.second);
}

std::vector<uint32_t> TLattice::anchorsCoveringCell(size_t cell) const
{
    if (mCellAnchorsOnly) return std::vector<uint32_t>(cellAnchorsBegin(cell), cellAnchorsEnd(cell));
    const CellElements& ce = mCellElements[cell];
    const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
    std::vector<uint32_t> out;
    for (size_t e = ce.firstElement; e < ce.firstElement + n; ++e)
        out.insert(out.end(), elementAnchorsBegin(e), elementAnchorsEnd(e));
    std::sort(out.begin(), out.end());
    out.erase(std::unique(out.begin(), out.end()), out.end());
    return out;
}

std::vector<std::string> TLattice::validate() const
{
    std::vector<std::string> errs;
    if (!mBuilt || mCellAnchorsOnly) {
        errs.push_back(mBuilt ? "lattice is built without its elements (build(true) completes it)" : "lattice is not built");
        return errs;
    }
    const IntBox dom = domain();
    // 1. Leaves are aligned octree cells inside the domain whose volumes add up to it.
    double volume = 0.0;
    for (size_t c = 0; c < mLeaves.size(); ++c) {
        const Node& nd = mNodes[size_t(mLeaves[c])];
        if (!isPowerOfTwo(nd.size)) errs.push_back("cell " + str(nd.origin) + " size not 2^k");
        for (int a = 0; a < 3; ++a) {
            if (nd.origin[a] < dom.lo[a] || nd.origin[a] + nd.size > dom.hi[a])
                errs.push_back("cell " + str(nd.origin) + " outside the domain");
            if ((nd.origin[a] - mOrigin[a]) % nd.size != 0)
                errs.push_back("cell " + str(nd.origin) + " not aligned to its size");
        }
        volume += double(nd.size) * nd.size * nd.size;
    }
    const Coord ext = dom.extent();
    if (volume != double(ext[0]) * ext[1] * ext[2]) errs.push_back("cells do not tile the domain");

    // 2. Each interior face is covered exactly by the cells on its other side, so knot
    // intervals on opposite sides of every cell sum to the same value.
    for (size_t c = 0; c < mLeaves.size(); ++c) {
        const IntBox cb = cellBox(c);
        for (int a = 0; a < 3; ++a)
            for (int side = 0; side < 2; ++side) {
                const int32_t f = side ? cb.hi[a] : cb.lo[a];
                if (f == dom.lo[a] || f == dom.hi[a]) continue;
                IntBox q = cb;
                q.lo[a] = side ? f : f - 1;
                q.hi[a] = side ? f + 1 : f;
                double area = 0.0;
                for (int32_t n : cellsOverlapping(q)) {
                    const IntBox nb = cellBox(size_t(n));
                    if ((side ? nb.lo[a] : nb.hi[a]) != f) {
                        errs.push_back("cell " + str(cb.lo) + " overlaps cell " + str(nb.lo));
                        continue;
                    }
                    double ar = 1.0;
                    for (int d = 0; d < 3; ++d)
                        if (d != a)
                            ar *= double(std::min(cb.hi[d], nb.hi[d]) - std::max(cb.lo[d], nb.lo[d]));
                    area += ar;
                }
                double full = 1.0;
                for (int d = 0; d < 3; ++d)
                    if (d != a) full *= double(cb.hi[d] - cb.lo[d]);
                if (area != full)
                    errs.push_back("face " + std::to_string(a) + (side ? "+" : "-") + " of cell " +
                                   str(cb.lo) + " is not covered by its neighbours");
            }
    }

    // 3. Every cell corner is an anchor; every real anchor is a corner of some cell; knot
    // vectors are ordered, centred on the anchor, inside the domain and as inferred.
    for (size_t c = 0; c < mLeaves.size(); ++c) {
        const IntBox cb = cellBox(c);
        for (int k = 0; k < 8; ++k) {
            const Coord v((k & 1) ? cb.hi[0] : cb.lo[0], (k & 2) ? cb.hi[1] : cb.lo[1],
                          (k & 4) ? cb.hi[2] : cb.lo[2]);
            if (findAnchor(v) < 0) errs.push_back("vertex " + str(v) + " has no anchor");
        }
    }
    for (size_t i = 0; i < mAnchors.size(); ++i) {
        const Anchor& an = mAnchors[i];
        if (!an.isPhantom()) {
            bool corner = false;
            for (int q = 0; q < 8 && !corner; ++q) {
                const std::array<int, 3> dir{{(q & 1) ? 1 : -1, (q & 2) ? 1 : -1, (q & 4) ? 1 : -1}};
                const int32_t n = leafNodeAt(an.position, dir);
                if (n < 0) continue;
                const Node& nd = mNodes[size_t(n)];
                bool ok = true;
                for (int a = 0; a < 3; ++a)
                    ok = ok && an.position[a] == (dir[a] > 0 ? nd.origin[a] : nd.origin[a] + nd.size);
                corner = ok;
            }
            if (!corner) errs.push_back("anchor " + str(an.position) + " is not a cell corner");
        }
        for (int a = 0; a < 3; ++a) {
            const IntKnots& k = an.knots[a];
            bool ok = k[0] >= dom.lo[a] && k[4] <= dom.hi[a] && k[0] < k[4];
            for (int j = 0; j < 4; ++j) ok = ok && k[j] <= k[j + 1];
            if (an.phantom[a] == 0) ok = ok && k[2] == an.position[a];
            // Interior knots are simple; only the domain boundary repeats.
            for (int j = 0; j < 4; ++j)
                if (k[j] == k[j + 1]) ok = ok && (k[j] == dom.lo[a] || k[j] == dom.hi[a]);
            if (!ok || k != inferKnots(an.position, an.phantom, a))
                errs.push_back("anchor " + str(an.position) + " has an invalid knot vector on axis " +
                               std::to_string(a));
        }
    }

    // 4. Elements tile their cells and each is covered by at least one basis function.
    for (size_t c = 0; c < mLeaves.size(); ++c) {
        const CellElements& ce = mCellElements[c];
        const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
        double vol = 0.0;
        for (size_t e = ce.firstElement; e < ce.firstElement + n; ++e) {
            const Coord x = mElementBoxes[e].extent();
            vol += double(x[0]) * x[1] * x[2];
            if (elementAnchorCount(e) == 0)
                errs.push_back("element at " + str(mElementBoxes[e].lo) + " has no basis function");
        }
        const Coord x = cellBox(c).extent();
        if (vol != double(x[0]) * x[1] * x[2])
            errs.push_back("elements of cell " + str(cellBox(c).lo) + " do not tile it");
    }
    return errs;
}

std::vector<bool> TLattice::structureBits() const
{
    std::vector<bool> bits;
    std::vector<int32_t> stack;
    for (int32_t r = 0; r < rootCount(); ++r) {
        stack.push_back(r);
        while (!stack.empty()) {
            const int32_t n = stack.back();
            stack.pop_back();
            const Node& nd = mNodes[size_t(n)];
            bits.push_back(!nd.isLeaf());
            if (!nd.isLeaf())
                for (int c = 7; c >= 0; --c) stack.push_back(nd.firstChild + c);
        }
    }
    return bits;
}

void TLattice::setStructureBits(const std::vector<bool>& bits)
{
    // One bit per node, pre-order: a consistent structure has rootCount() + 8 x (ones) bits,
    // and that many nodes, reserved at once (growth by doubling would leave up to half unused).
    const size_t ones = size_t(std::count(bits.begin(), bits.end(), true));
    if (bits.size() != size_t(rootCount()) + 8 * ones)
        throw ValueError("lattice structure has " + std::to_string(bits.size()) + " bits for " +
                         std::to_string(size_t(rootCount()) + 8 * ones) + " nodes");
    mNodes.resize(size_t(rootCount())); // the roots (made by the constructor) stay
    mNodes.reserve(bits.size());
    for (Node& n : mNodes) {
        n.firstChild = -1;
        n.leaf = -1;
    }
    mBuilt = false;
    mKeysBuilt = false;
    // A root's subtree is a run of the pre-order bits, and its descendants a run of node
    // indices (each split appends its eight children; a root's come before the next root's):
    // find both runs, then build the roots in parallel, each as the serial order would.
    const size_t nroot = size_t(rootCount());
    std::vector<size_t> bitAt(nroot + 1), nodeAt(nroot + 1);
    size_t pos = 0, next = nroot;
    for (size_t r = 0; r < nroot; ++r) {
        bitAt[r] = pos;
        nodeAt[r] = next;
        for (size_t need = 1; need > 0; --need) {
            if (pos >= bits.size()) throw ValueError("lattice structure bits end early");
            if (bits[pos++]) {
                need += 8;
                next += 8;
            }
        }
    }
    mNodes.resize(next); // every node written below
    std::atomic<bool> oneVoxel{false};
    util::forRange(nroot, true, 64, [&](size_t b, size_t e) {
        std::vector<int32_t> stack;
        for (size_t r = b; r < e && !oneVoxel.load(std::memory_order_relaxed); ++r) {
            size_t p = bitAt[r];
            int32_t out = int32_t(nodeAt[r]);
            stack.assign(1, int32_t(r));
            while (!stack.empty()) {
                const int32_t n = stack.back();
                stack.pop_back();
                if (!bits[p++]) continue;
                Node& nd = mNodes[size_t(n)];
                if (nd.size < 2) {
                    oneVoxel = true;
                    break;
                }
                const int32_t half = nd.size / 2;
                for (int c = 0; c < 8; ++c) {
                    Node& ch = mNodes[size_t(out + c)];
                    ch = Node();
                    ch.origin = nd.origin + Coord((c & 1) ? half : 0, (c & 2) ? half : 0, (c & 4) ? half : 0);
                    ch.size = half;
                    ch.parent = n;
                }
                nd.firstChild = out;
                for (int c = 7; c >= 0; --c) stack.push_back(out + c);
                out += 8;
            }
        }
    });
    if (oneVoxel) throw ValueError("lattice structure splits a one-voxel cell");
    if (pos != bits.size()) throw ValueError("lattice structure has trailing bits");
}

} // namespace lattice
} // namespace tsvdb
