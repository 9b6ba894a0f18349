// SPDX-License-Identifier: Apache-2.0
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/lattice/FaceMasks.h>

#include <gtest/gtest.h>

#include <tbb/parallel_for.h>

#include <algorithm>

using namespace tsvdb;
using namespace tsvdb::test;
using lattice::IntKnots;

namespace {
IntKnots knotsOf(const TLattice& lat, const Coord& p, int axis, std::array<int8_t, 3> ph = {{0, 0, 0}})
{
    const int64_t a = lat.findAnchor(p, ph);
    EXPECT_GE(a, 0) << "no anchor at " << p;
    return a >= 0 ? lat.anchors()[size_t(a)].knots[axis] : IntKnots{};
}

int32_t leafNodeContaining(const TLattice& lat, const Coord& lo)
{
    for (size_t n = 0; n < lat.nodes().size(); ++n)
        if (lat.nodes()[n].isLeaf() && lat.nodes()[n].origin == lo) return int32_t(n);
    return -1;
}
} // namespace

TEST(TestTLattice, UniformLatticeIsClampedTensorProduct)
{
    TLattice lat(Coord(0), 4, Coord(2, 2, 2));
    lat.build();
    EXPECT_TRUE(lat.validate().empty());
    EXPECT_EQ(lat.cellCount(), 8u);
    // 3 vertices + 2 phantom layers per axis: the n + 3 functions of a clamped cubic.
    EXPECT_EQ(lat.anchorCount(), 125u);
    EXPECT_EQ(knotsOf(lat, Coord(0, 4, 4), 0), (IntKnots{0, 0, 0, 4, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(0, 4, 4), 0, {{-1, 0, 0}}), (IntKnots{0, 0, 0, 0, 4}));
    EXPECT_EQ(knotsOf(lat, Coord(4, 4, 4), 0), (IntKnots{0, 0, 4, 8, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(8, 4, 4), 0), (IntKnots{0, 4, 8, 8, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(8, 4, 4), 0, {{1, 0, 0}}), (IntKnots{4, 8, 8, 8, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(8, 8, 8), 1, {{1, 0, 1}}), (IntKnots{0, 4, 8, 8, 8}));
    EXPECT_EQ(lat.elementCount(), 8u);
    for (size_t e = 0; e < lat.elementCount(); ++e) EXPECT_EQ(lat.elementAnchorCount(e), 64u);
}

// Configuration A: one 8^3 root split once, its low corner child split again. The vertex
// (2,2,4) lies inside the lower face of the big cell [0,4]x[0,4]x[4,8]: a face T-junction.
TEST(TestTLattice, KnotsAtFaceTJunction)
{
    TLattice lat(Coord(0), 8, Coord(1));
    lat.split(0);
    lat.split(leafNodeContaining(lat, Coord(0, 0, 0)));
    lat.build();
    ASSERT_TRUE(lat.validate().empty());
    EXPECT_EQ(knotsOf(lat, Coord(2, 2, 4), 0), (IntKnots{0, 0, 2, 4, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(2, 2, 4), 1), (IntKnots{0, 0, 2, 4, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(2, 2, 4), 2), (IntKnots{0, 2, 4, 8, 8}));
    // The outer corner of the refined block sees the fine knot 2 on its low side only.
    for (int a = 0; a < 3; ++a) EXPECT_EQ(knotsOf(lat, Coord(4, 4, 4), a), (IntKnots{0, 2, 4, 8, 8}));
    // A centre vertex of the refined block: every walk leaves it through fine cells.
    for (int a = 0; a < 3; ++a) EXPECT_EQ(knotsOf(lat, Coord(2, 2, 2), a), (IntKnots{0, 0, 2, 4, 8}));
}

// Same lattice: (2,4,4) is the midpoint of the edge y=4,z=4 shared by three big cells: an edge
// T-junction.
TEST(TestTLattice, KnotsAtEdgeTJunction)
{
    TLattice lat(Coord(0), 8, Coord(1));
    lat.split(0);
    lat.split(leafNodeContaining(lat, Coord(0, 0, 0)));
    lat.build();
    EXPECT_EQ(knotsOf(lat, Coord(2, 4, 4), 0), (IntKnots{0, 0, 2, 4, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(2, 4, 4), 1), (IntKnots{0, 2, 4, 8, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(2, 4, 4), 2), (IntKnots{0, 2, 4, 8, 8}));
    // Its phantom-free neighbour on the domain face x=0 has a phantom copy.
    EXPECT_EQ(knotsOf(lat, Coord(0, 4, 4), 0, {{-1, 0, 0}}), (IntKnots{0, 0, 0, 0, 2}));
}

// Configuration C: two roots of 8 along x, the first split into 4s. The vertex (8,4,4) lies in
// the middle of the unrefined root's face x=8; knots mix fine and coarse intervals.
TEST(TestTLattice, KnotsAcrossRootsWithTJunction)
{
    TLattice lat(Coord(0), 8, Coord(2, 1, 1));
    lat.split(0);
    lat.build();
    ASSERT_TRUE(lat.validate().empty());
    EXPECT_EQ(knotsOf(lat, Coord(8, 4, 4), 0), (IntKnots{0, 4, 8, 16, 16}));
    EXPECT_EQ(knotsOf(lat, Coord(8, 4, 4), 1), (IntKnots{0, 0, 4, 8, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(8, 4, 4), 2), (IntKnots{0, 0, 4, 8, 8}));
    EXPECT_EQ(knotsOf(lat, Coord(4, 4, 4), 0), (IntKnots{0, 0, 4, 8, 16}));
    EXPECT_EQ(knotsOf(lat, Coord(16, 8, 8), 0, {{1, 0, 0}}), (IntKnots{8, 16, 16, 16, 16}));
    EXPECT_EQ(knotsOf(lat, Coord(16, 8, 8), 0), (IntKnots{4, 8, 16, 16, 16}));
    // The coarse root's interior is cut by the fine knot planes y=4, z=4 reaching into it.
    const int32_t c = lat.cellAt(Vec3d(12, 4, 4));
    ASSERT_GE(c, 0);
    const auto& ce = lat.cellElements(size_t(c));
    EXPECT_EQ(ce.count[0], 1);
    EXPECT_EQ(ce.count[1], 2);
    EXPECT_EQ(ce.count[2], 2);
}

TEST(TestTLattice, KnotsInsideUniformRegionsMatchTheWalk)
{
    // Roots refined to one leaf edge with neighbours of the same edge take the locator's
    // uniform shortcut; validate() checks every anchor's knots against inferKnots' walk, here
    // next to a corner refined further (T-junctions) and at the domain's faces.
    for (int32_t edge : {1, 2, 4}) {
        TLattice lat(Coord(-8, 0, 8), 8, Coord(4, 3, 3));
        lat.refineUniform(edge);
        for (int round = 0; round < 2; ++round)
            for (size_t n = 0, nn = lat.nodes().size(); n < nn; ++n) {
                const lattice::Node& nd = lat.nodes()[n];
                if (nd.isLeaf() && nd.size > 1 && nd.origin[0] < 0 && nd.origin[1] < 8 && nd.origin[2] < 16)
                    lat.split(int32_t(n));
            }
        lat.balance();
        lat.build();
        const auto errs = lat.validate();
        EXPECT_TRUE(errs.empty()) << "edge " << edge << ": " << errs.front();
        // A vertex deep inside the uniform part: two steps of the edge each way.
        const Coord p(-8 + 20, 12, 8 + 12);
        EXPECT_EQ(knotsOf(lat, p, 0), (IntKnots{p[0] - 2 * edge, p[0] - edge, p[0], p[0] + edge, p[0] + 2 * edge}));
        // At the high z face, clamped.
        const Coord q(-8 + 20, 12, 32);
        EXPECT_EQ(knotsOf(lat, q, 2), (IntKnots{32 - 2 * edge, 32 - edge, 32, 32, 32}));
    }
}

TEST(TestTLattice, KnotsInsideFineShellsMatchTheWalk)
{
    // A shell refined to one-voxel leaves through roots that also hold coarser leaves (as a fit
    // refines a fog volume's edge): validate() checks every anchor's knots, from the locator's
    // leaf maps, against inferKnots' walk, in the shell, beside its coarser sides and at the
    // domain's faces.
    TLattice lat(Coord(-8, 0, 8), 8, Coord(4, 3, 3));
    lat.refineUniform(4);
    const Vec3d c(9.5, 11.0, 20.5);
    for (bool again = true; again;) {
        again = false;
        for (size_t n = 0, nn = lat.nodes().size(); n < nn; ++n) {
            const lattice::Node nd = lat.nodes()[n];
            if (!nd.isLeaf() || nd.size == 1) continue;
            // The leaf's distance range to the centre meets the shell 5..9.
            double lo = 0, hi = 0;
            for (int a = 0; a < 3; ++a) {
                const double l = nd.origin[a] - c[a], u = nd.origin[a] + nd.size - c[a];
                const double near = l > 0 ? l : u < 0 ? -u : 0, far = std::max(std::abs(l), std::abs(u));
                lo += near * near;
                hi += far * far;
            }
            if (std::sqrt(lo) < 9.0 && std::sqrt(hi) > 5.0) {
                lat.split(int32_t(n));
                again = true;
            }
        }
    }
    lat.balance();
    lat.build();
    const auto errs = lat.validate();
    EXPECT_TRUE(errs.empty()) << errs.front();
    // A vertex in the shell's middle: two steps of one each way, on every axis.
    const Coord p(9 + 7, 11, 20);
    for (int a = 0; a < 3; ++a) EXPECT_EQ(knotsOf(lat, p, a), (IntKnots{p[a] - 2, p[a] - 1, p[a], p[a] + 1, p[a] + 2}));
}

TEST(TestTLattice, VertexKeysFromTheLeafMapsMatchTheLeafCorners)
{
    // The locator's plane-by-plane vertices against the corners of every leaf (build()): random
    // octrees of several root sizes and counts, uniformly refined ones (every root one size,
    // the grid shortcut) and mixtures, with 1 and 2 threads.
    std::mt19937_64 rng(23);
    for (int trial = 0; trial < 18; ++trial) {
        const int root = trial < 6 ? 8 : trial < 12 ? 16 : 32;
        const Coord counts(1 + trial % 3, 1 + (trial / 3) % 2, 1 + (trial / 2) % 3);
        TLattice lat = randomLattice(rng, Coord(-8 * (trial % 4), 16, 3 - trial), root, counts, 6 + 5 * trial,
                                     trial % 5 == 4 ? 2 : 1);
        if (trial % 6 == 5) { // every root split to one edge, then a few of its leaves further
            lat = TLattice(Coord(0, -root, 0), root, counts);
            lat.refineUniform(root / 4);
            for (size_t n = 0, k = 0, nn = lat.nodes().size(); n < nn && k < 3; n += 97)
                if (lat.nodes()[n].isLeaf() && lat.nodes()[n].size > 1) {
                    lat.split(int32_t(n));
                    ++k;
                }
            lat.build();
        }
        TLattice copy = unbuiltCopy(lat);
        const lattice::LeafLocator locator(copy, true);
        ASSERT_FALSE(locator.needsLattice());
        // The vertices: the anchors' distinct positions (phantoms share their vertex's).
        std::vector<uint64_t> expected;
        for (uint64_t k : lat.anchorKeys())
            if (expected.empty() || expected.back() != k >> 5) expected.push_back(k >> 5);
        std::vector<uint64_t, lattice::DefaultInitAllocator<uint64_t>> serial, threaded;
        locator.vertexKeys(serial, false);
        locator.vertexKeys(threaded, true);
        EXPECT_TRUE(std::equal(serial.begin(), serial.end(), expected.begin(), expected.end())) << "trial " << trial;
        EXPECT_TRUE(serial == threaded) << "trial " << trial;
        // And the anchor keys from them (or from the leaves, for a domain of few leaves).
        copy.buildKeys(locator);
        EXPECT_EQ(copy.anchorKeys(), lat.anchorKeys()) << "trial " << trial;
    }
}

TEST(TestTLattice, FaceMasksGiveEveryAnchorsKnots)
{
    // The knots from the lines' face masks against the lattice's walk (inferKnots) for every
    // anchor, phantoms included: random octrees of every mapped root size (a root's pattern
    // of one leaf size, refined roots bit by bit, supports across roots and at the domain's
    // faces, lines across several mask words), and the same masks with 1 and 2 threads.
    std::mt19937_64 rng(29);
    for (int trial = 0; trial < 12; ++trial) {
        const int root = 1 << (1 + trial % 5); // 2 .. 32
        const Coord counts(1 + trial % 3, 2 + (trial / 3) % 3, 1 + (trial / 2) % 4);
        const TLattice lat = randomLattice(rng, Coord(-root * (trial % 3), 5 * trial, -7), root, counts,
                                           3 + 12 * trial, trial % 4 == 3 ? 2 : 1);
        const lattice::LeafLocator locator(lat, true);
        ASSERT_FALSE(locator.needsLattice());
        const lattice::FaceMasks serial(locator, false), threaded(locator, true);
        const Coord o = lat.origin();
        for (size_t a = 0; a < lat.anchorCount(); ++a) {
            const lattice::Anchor& an = lat.anchors()[a];
            const int32_t rel[3] = {an.position[0] - o[0], an.position[1] - o[1], an.position[2] - o[2]};
            std::array<IntKnots, 3> ks, kt;
            serial.knots(rel, an.phantom, ks);
            threaded.knots(rel, an.phantom, kt);
            for (int ax = 0; ax < 3; ++ax) {
                IntKnots want = lat.inferKnots(an.position, an.phantom, ax);
                for (int32_t& t : want) t -= o[ax];
                ASSERT_EQ(ks[size_t(ax)], want) << "trial " << trial << ", anchor at " << an.position << ", axis " << ax;
                ASSERT_EQ(kt[size_t(ax)], want) << "trial " << trial;
            }
        }
    }
    // A locator without the maps (roots over LeafLocator::kMaxMappedRoot) is refused.
    const TLattice big(Coord(0), 64, Coord(1));
    const lattice::LeafLocator unmapped(big);
    ASSERT_TRUE(unmapped.needsLattice());
    EXPECT_THROW(lattice::FaceMasks m(unmapped), ValueError);
}

TEST(TestTLattice, RandomLatticesAreValid)
{
    std::mt19937_64 rng(11);
    for (int trial = 0; trial < 14; ++trial) {
        const Coord counts(1 + trial % 3, 1 + (trial / 3) % 2, 1);
        // The last two: cells of 256 and 128 voxels next to small ones (cuts of cells over 64
        // voxels; supports across several roots).
        TLattice lat = trial < 12 ? randomLattice(rng, Coord(-8, 16, 0), 8, counts, 10 + 4 * trial)
                                  : randomLattice(rng, Coord(-8, 16, 0), 256, counts, 12, 4);
        const auto errs = lat.validate();
        EXPECT_TRUE(errs.empty()) << errs.front();
        // Every element knows exactly the anchors whose support box overlaps it.
        for (size_t e = 0; e < lat.elementCount(); e += 7) {
            const auto& eb = lat.elementBox(e);
            std::vector<uint32_t> brute;
            for (size_t a = 0; a < lat.anchorCount(); ++a) {
                const auto& an = lat.anchors()[a];
                bool in = true;
                for (int ax = 0; ax < 3; ++ax)
                    in = in && an.knots[ax][0] < eb.hi[ax] && eb.lo[ax] < an.knots[ax][4];
                if (in) brute.push_back(uint32_t(a));
            }
            std::vector<uint32_t> have(lat.elementAnchorsBegin(e), lat.elementAnchorsEnd(e));
            EXPECT_EQ(have, brute);
            // No knot of a covering function crosses the element's interior.
            for (uint32_t a : have)
                for (int ax = 0; ax < 3; ++ax)
                    for (int32_t k : lat.anchors()[a].knots[ax])
                        EXPECT_FALSE(k > eb.lo[ax] && k < eb.hi[ax]);
        }
    }
}

TEST(TestTLattice, StructureBitsRoundTrip)
{
    std::mt19937_64 rng(5);
    TLattice lat = randomLattice(rng, Coord(0), 16, Coord(2, 1, 2), 40);
    TLattice copy(lat.origin(), lat.rootSize(), lat.rootCounts());
    copy.setStructureBits(lat.structureBits());
    copy.build();
    ASSERT_EQ(copy.cellCount(), lat.cellCount());
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        EXPECT_EQ(copy.cellBox(c).lo, lat.cellBox(c).lo);
        EXPECT_EQ(copy.cellBox(c).hi, lat.cellBox(c).hi);
    }
    EXPECT_EQ(copy.anchorCount(), lat.anchorCount());
    std::vector<bool> bad = lat.structureBits();
    bad.push_back(false);
    EXPECT_THROW(copy.setStructureBits(bad), ValueError);
    bad.resize(bad.size() - 2);
    EXPECT_THROW(copy.setStructureBits(bad), ValueError);
}

TEST(TestTLattice, StructureBitsGiveTheSerialNodeOrder)
{
    // setStructureBits gives the nodes of splitting in pre-order, one root after another:
    // node indices are part of what a lattice exposes (cell order, and so file bytes, follow
    // them), so any faster construction must keep them.
    std::mt19937_64 rng(9);
    for (int trial = 0; trial < 4; ++trial) {
        TLattice lat = randomLattice(rng, Coord(-8, 0, 8), 8, Coord(5, 3, 4 + trial), 150 + 100 * trial);
        const std::vector<bool> bits = lat.structureBits();
        TLattice serial(lat.origin(), lat.rootSize(), lat.rootCounts());
        size_t pos = 0;
        for (int32_t r = 0; r < serial.rootCount(); ++r) {
            std::vector<int32_t> stack{r};
            while (!stack.empty()) {
                const int32_t n = stack.back();
                stack.pop_back();
                if (!bits[pos++]) continue;
                serial.split(n);
                for (int c = 7; c >= 0; --c) stack.push_back(serial.nodes()[size_t(n)].firstChild + c);
            }
        }
        TLattice parallel(lat.origin(), lat.rootSize(), lat.rootCounts());
        parallel.setStructureBits(bits);
        ASSERT_EQ(parallel.nodes().size(), serial.nodes().size());
        for (size_t n = 0; n < serial.nodes().size(); ++n) {
            const lattice::Node &a = parallel.nodes()[n], &b = serial.nodes()[n];
            EXPECT_TRUE(a.origin == b.origin && a.size == b.size && a.parent == b.parent && a.firstChild == b.firstChild)
                << "node " << n;
        }
    }
}

TEST(TestTLattice, LeafLocatorFromStructureBitsMatchesTheOctreesLocator)
{
    // The evaluation-only read builds the locator from the structure bits, with no octree:
    // the same leaves, knots and vertex keys as the locator of the built lattice, and the
    // same refusals (and messages) as setStructureBits.
    std::mt19937_64 rng(41);
    const struct {
        Coord origin;
        int root;
        Coord counts;
        int splits;
    } cases[] = {{Coord(-8, 0, 8), 8, Coord(5, 3, 4), 200}, {Coord(0), 16, Coord(2, 1, 2), 60},
                 {Coord(4, -4, 0), 4, Coord(3, 3, 3), 80}, {Coord(0), 32, Coord(1, 2, 1), 90}};
    for (const auto& cs : cases) {
        TLattice lat = randomLattice(rng, cs.origin, cs.root, cs.counts, cs.splits);
        lat.build();
        const std::vector<bool> bits = lat.structureBits();
        const lattice::LeafLocator fromTree(lat);
        TLattice shell(lat.origin(), lat.rootSize(), lat.rootCounts());
        const lattice::LeafLocator fromBits(shell, bits);
        EXPECT_FALSE(fromBits.needsLattice());
        const lattice::IntBox dom = lat.domain();
        for (int32_t x = dom.lo[0]; x < dom.hi[0]; ++x)
            for (int32_t y = dom.lo[1]; y < dom.hi[1]; ++y)
                for (int32_t z = dom.lo[2]; z < dom.hi[2]; ++z) {
                    Coord la, lb;
                    int32_t sa = 0, sb = 0;
                    fromTree.leaf(Coord(x, y, z), la, sa);
                    fromBits.leaf(Coord(x, y, z), lb, sb);
                    ASSERT_TRUE(la == lb && sa == sb) << Coord(x, y, z);
                }
        for (size_t a = 0; a < lat.anchorCount(); ++a) {
            const lattice::Anchor& an = lat.anchors()[a];
            std::array<lattice::IntKnots, 3> ka, kb;
            fromTree.knots(an.position, an.phantom, ka);
            fromBits.knots(an.position, an.phantom, kb);
            EXPECT_TRUE(ka == kb) << "anchor " << a;
        }
        std::vector<uint64_t, lattice::DefaultInitAllocator<uint64_t>> va, vb;
        fromTree.vertexKeys(va);
        fromBits.vertexKeys(vb);
        EXPECT_TRUE(va == vb);
        TLattice keysOnly(lat.origin(), lat.rootSize(), lat.rootCounts());
        keysOnly.buildKeysWithoutOctree(fromBits);
        EXPECT_EQ(keysOnly.anchorKeys(), lat.anchorKeys());

        // Bad bits: refused as setStructureBits refuses them, word for word.
        auto message = [&](auto&& f) {
            try {
                f();
            } catch (const ValueError& e) {
                return std::string(e.what());
            }
            return std::string("accepted");
        };
        std::vector<std::vector<bool>> bad;
        bad.push_back(bits);
        bad.back().push_back(false); // a bit too many
        bad.push_back(bits);
        bad.back().resize(bits.size() - 1); // a bit too few
        bad.push_back(bits);
        bad.back().resize(bits.size() - 8); // a whole split's children missing
        bad.push_back(bits);
        bad.back().insert(bad.back().begin(), 8, false); // eight bits too many, all leaves
        for (size_t i = 0; i < bad.size(); ++i) {
            TLattice t(lat.origin(), lat.rootSize(), lat.rootCounts());
            const std::string expected = message([&] { t.setStructureBits(bad[i]); });
            const std::string got = message([&] { lattice::LeafLocator l(shell, bad[i]); });
            EXPECT_NE(expected, "accepted") << "bad bits " << i;
            EXPECT_EQ(got, expected) << "bad bits " << i;
        }
    }
    // A split of a one-voxel cell: a 1-voxel root split once.
    TLattice one(Coord(0), 1, Coord(1, 1, 1));
    std::vector<bool> split(9, false);
    split[0] = true;
    std::string msg;
    try {
        lattice::LeafLocator l(one, split);
    } catch (const ValueError& e) {
        msg = e.what();
    }
    EXPECT_EQ(msg, "lattice structure splits a one-voxel cell");
}

TEST(TestTLattice, PointQueries)
{
    std::mt19937_64 rng(3);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 30);
    const auto dom = lat.domain();
    for (int i = 0; i < 2000; ++i) {
        const Vec3d p = randomPoint(rng, dom);
        const int32_t c = lat.cellAt(p);
        ASSERT_GE(c, 0);
        const auto cb = lat.cellBox(size_t(c));
        for (int a = 0; a < 3; ++a) {
            EXPECT_LE(cb.lo[a], p[a]);
            EXPECT_LT(p[a], cb.hi[a]);
        }
        // anchorsCovering: exactly the anchors whose open support contains p.
        std::vector<uint32_t> brute;
        for (size_t a = 0; a < lat.anchorCount(); ++a) {
            const auto& an = lat.anchors()[a];
            bool in = true;
            for (int ax = 0; ax < 3; ++ax) in = in && an.knots[ax][0] < p[ax] && p[ax] < an.knots[ax][4];
            if (in) brute.push_back(uint32_t(a));
        }
        EXPECT_EQ(lat.anchorsCovering(p), brute);
    }
    EXPECT_EQ(lat.cellAt(Vec3d(-0.1, 1, 1)), -1);
    EXPECT_GE(lat.cellAt(Vec3d(16, 16, 8)), 0); // the upper faces are closed
    EXPECT_EQ(lat.cellAt(Vec3d(16.01, 1, 1)), -1);
    // cellsInSupport agrees with a scan of all cells.
    for (size_t a = 0; a < lat.anchorCount(); a += 5) {
        const auto& an = lat.anchors()[a];
        std::vector<int32_t> brute;
        for (size_t c = 0; c < lat.cellCount(); ++c) {
            const auto cb = lat.cellBox(c);
            bool in = true;
            for (int ax = 0; ax < 3; ++ax) in = in && an.knots[ax][0] < cb.hi[ax] && cb.lo[ax] < an.knots[ax][4];
            if (in) brute.push_back(int32_t(c));
        }
        EXPECT_EQ(lat.cellsInSupport(a), brute);
        // elementsInSupport: exactly the elements whose anchor list holds a.
        std::vector<uint32_t> elems;
        for (size_t e = 0; e < lat.elementCount(); ++e)
            if (std::count(lat.elementAnchorsBegin(e), lat.elementAnchorsEnd(e), uint32_t(a))) elems.push_back(uint32_t(e));
        EXPECT_EQ(lat.elementsInSupport(a), elems);
    }
}

TEST(TestTLattice, BadArguments)
{
    EXPECT_THROW(TLattice(Coord(0), 6, Coord(1)), ValueError);
    EXPECT_THROW(TLattice(Coord(0), 8, Coord(0, 1, 1)), ValueError);
    EXPECT_THROW(TLattice(Coord(0), 1 << 20, Coord(1)), ValueError);
    TLattice lat(Coord(0), 2, Coord(1));
    lat.split(0);
    EXPECT_THROW(lat.split(0), ValueError); // not a leaf
    EXPECT_THROW(lat.split(1), ValueError); // one voxel
    EXPECT_THROW(lat.split(99), ValueError);
}

TEST(TestTLattice, BuildWithoutElementAnchorsFiltersCellAnchorsToTheSameLists)
{
    std::mt19937_64 rng(5);
    for (int trial = 0; trial < 3; ++trial) {
        const TLattice eager = randomLattice(rng, Coord(0), 8, Coord(2, 1, 2), 30);
        TLattice cells = unbuiltCopy(eager), completed = unbuiltCopy(eager);
        ASSERT_FALSE(cells.isBuilt());
        cells.build(/*elementAnchors=*/false);
        ASSERT_TRUE(eager.hasElementAnchors());
        ASSERT_FALSE(cells.hasElementAnchors());
        ASSERT_EQ(cells.cellCount(), eager.cellCount());
        EXPECT_EQ(cells.elementCount(), 0u) << "elements are made per cell on demand";
        EXPECT_FALSE(cells.validate().empty()) << "validation needs the elements";
        size_t cut = 0;
        std::array<std::vector<int32_t>, 3> cuts, eagerCuts;
        std::vector<uint32_t> scratch;
        for (size_t c = 0; c < eager.cellCount(); ++c) {
            const auto& ce = eager.cellElements(c);
            const size_t n = size_t(ce.count[0]) * ce.count[1] * ce.count[2];
            cut += n > 1 ? 1 : 0;
            // Cuts on demand: the eager lattice's breakpoints, between the cell's faces.
            cells.cellCuts(c, cuts);
            eager.cellCuts(c, eagerCuts);
            const lattice::IntBox cb = eager.cellBox(c);
            const int32_t* br = eager.breakpoints().data() + ce.firstBreak;
            for (int a = 0; a < 3; ++a) {
                std::vector<int32_t> want{cb.lo[a]};
                for (int i = 0; i + 1 < ce.count[a]; ++i) want.push_back(*br++);
                want.push_back(cb.hi[a]);
                ASSERT_EQ(cuts[size_t(a)], want) << "cell " << c << " axis " << a;
                ASSERT_EQ(eagerCuts[size_t(a)], want) << "cell " << c << " axis " << a;
            }
            // Cell anchors: sorted, the union of the cell's element anchors.
            std::vector<uint32_t> cellList(cells.cellAnchorsBegin(c), cells.cellAnchorsEnd(c));
            ASSERT_TRUE(std::is_sorted(cellList.begin(), cellList.end()));
            EXPECT_EQ(cellList, eager.anchorsCoveringCell(c));
            EXPECT_EQ(cells.anchorsCoveringCell(c), eager.anchorsCoveringCell(c));
            // Element anchors from the cell's list and the element's box.
            for (size_t e = ce.firstElement; e < ce.firstElement + n; ++e) {
                const auto r = cells.cellElementAnchors(c, eager.elementBox(e), n == 1, scratch);
                EXPECT_EQ(std::vector<uint32_t>(r.first, r.second),
                          std::vector<uint32_t>(eager.elementAnchorsBegin(e), eager.elementAnchorsEnd(e)));
            }
        }
        EXPECT_GT(cut, 0u) << "the lattice must have cells cut into several elements";
        for (int i = 0; i < 200; ++i) {
            const Vec3d p = randomPoint(rng, eager.domain());
            EXPECT_EQ(cells.anchorsCovering(p), eager.anchorsCovering(p));
        }
        // The cell lists are made per root on first use: from many threads at once (cells in
        // reverse, through a copy, which shares them), they are the same lists.
        TLattice fresh = unbuiltCopy(eager);
        fresh.build(false);
        const TLattice shared = fresh;
        std::vector<std::vector<uint32_t>> lists(eager.cellCount());
        tbb::parallel_for(size_t(0), eager.cellCount(), [&](size_t i) {
            const size_t c = eager.cellCount() - 1 - i;
            const TLattice& l = (c % 2) ? fresh : shared;
            lists[c].assign(l.cellAnchorsBegin(c), l.cellAnchorsEnd(c));
        });
        for (size_t c = 0; c < eager.cellCount(); ++c) {
            ASSERT_EQ(lists[c], eager.anchorsCoveringCell(c)) << "cell " << c;
            ASSERT_EQ(fresh.cellAnchorsBegin(c), shared.cellAnchorsBegin(c)) << "copies share the lists";
        }
        // Lists made for the caller (not kept): the same lists, cuts and element anchors.
        {
            TLattice::RootCellLists own;
            std::array<std::vector<int32_t>, 3> cutsOwn, cutsKept;
            std::vector<uint32_t> scratchOwn, scratchKept;
            for (int32_t r = 0; r < fresh.rootCount(); ++r) {
                fresh.makeRootCellLists(size_t(r), own);
                for (size_t c = 0; c < fresh.cellCount(); ++c) {
                    if (fresh.rootOfCell(c) != r) continue;
                    ASSERT_EQ(std::vector<uint32_t>(own.begin(c), own.end(c)), lists[c]) << "cell " << c;
                    fresh.cellCuts(c, own, cutsOwn);
                    fresh.cellCuts(c, cutsKept);
                    ASSERT_EQ(cutsOwn, cutsKept) << "cell " << c;
                    lattice::IntBox eb; // the cell's last element
                    bool whole = true;
                    for (int ax = 0; ax < 3; ++ax) {
                        const size_t m = cutsOwn[size_t(ax)].size();
                        eb.lo[ax] = cutsOwn[size_t(ax)][m - 2];
                        eb.hi[ax] = cutsOwn[size_t(ax)][m - 1];
                        whole = whole && m == 2;
                    }
                    const auto x = fresh.cellElementAnchors(c, eb, whole, own, scratchOwn);
                    const auto y = fresh.cellElementAnchors(c, eb, whole, scratchKept);
                    ASSERT_EQ(std::vector<uint32_t>(x.first, x.second), std::vector<uint32_t>(y.first, y.second));
                }
            }
            EXPECT_THROW(eager.makeRootCellLists(0, own), tsvdb::ValueError);
        }
        // Root lists: exactly the anchors whose support meets the root's interior.
        for (int32_t r = 0; r < fresh.rootCount(); ++r) {
            std::vector<uint32_t> want;
            const lattice::Node& root = fresh.nodes()[size_t(r)];
            for (size_t a = 0; a < fresh.anchorCount(); ++a) {
                const auto& an = fresh.anchors()[a];
                bool meets = true;
                for (int ax = 0; ax < 3; ++ax)
                    meets = meets && an.knots[ax][0] < root.origin[ax] + root.size && root.origin[ax] < an.knots[ax][4];
                if (meets) want.push_back(uint32_t(a));
            }
            EXPECT_EQ(std::vector<uint32_t>(fresh.rootAnchorsBegin(size_t(r)), fresh.rootAnchorsEnd(size_t(r))), want);
        }
        for (size_t c = 0; c < eager.cellCount(); ++c) {
            const lattice::IntBox b = eager.cellBox(c);
            const lattice::Node& root = eager.nodes()[size_t(fresh.rootOfCell(c))];
            for (int ax = 0; ax < 3; ++ax) {
                ASSERT_GE(b.lo[ax], root.origin[ax]);
                ASSERT_LE(b.hi[ax], root.origin[ax] + root.size);
            }
        }
        for (int32_t r = 0; r < fresh.rootCount(); ++r) // a full build keeps the same root lists
            EXPECT_EQ(std::vector<uint32_t>(eager.rootAnchorsBegin(size_t(r)), eager.rootAnchorsEnd(size_t(r))),
                      std::vector<uint32_t>(fresh.rootAnchorsBegin(size_t(r)), fresh.rootAnchorsEnd(size_t(r))));

        // A later full build completes the elements and their lists.
        completed.build(false);
        completed.build(true);
        ASSERT_TRUE(completed.hasElementAnchors());
        EXPECT_TRUE(completed.validate().empty());
        EXPECT_EQ(completed.cellAnchorsBegin(0), nullptr);
        ASSERT_EQ(completed.elementCount(), eager.elementCount());
        ASSERT_EQ(completed.breakpoints(), eager.breakpoints());
        for (size_t e = 0; e < eager.elementCount(); ++e)
            ASSERT_EQ(std::vector<uint32_t>(completed.elementAnchorsBegin(e), completed.elementAnchorsEnd(e)),
                      std::vector<uint32_t>(eager.elementAnchorsBegin(e), eager.elementAnchorsEnd(e)));
    }
}

TEST(TestTLattice, LeavesAroundVertexMatchesLeafNodeAt)
{
    std::mt19937_64 rng(12);
    for (int trial = 0; trial < 3; ++trial) {
        const TLattice lat = randomLattice(rng, Coord(-8), 8, Coord(2, 2, 1), 40);
        for (const auto& an : lat.anchors()) {
            int32_t got[8];
            lat.leavesAroundVertex(an.position, got);
            for (int q = 0; q < 8; ++q)
                ASSERT_EQ(got[q], lat.leafNodeAt(an.position, {(q & 1) ? 1 : -1, (q & 2) ? 1 : -1, (q & 4) ? 1 : -1}))
                    << an.position << " octant " << q;
        }
    }
}

namespace {
/// Leaves as (origin, size), sorted: the octree independent of node numbering.
std::vector<std::pair<std::array<int32_t, 3>, int32_t>> leafSet(const TLattice& lat)
{
    std::vector<std::pair<std::array<int32_t, 3>, int32_t>> out;
    for (const auto& nd : lat.nodes())
        if (nd.isLeaf()) out.push_back({{nd.origin[0], nd.origin[1], nd.origin[2]}, nd.size});
    std::sort(out.begin(), out.end());
    return out;
}
} // namespace

TEST(TestTLattice, BalanceFromNewNodesGradesLikeAFullBalance)
{
    std::mt19937_64 rng(5);
    size_t total = 0;
    for (int trial = 0; trial < 12; ++trial) {
        const Coord counts(1 + trial % 3, 1 + (trial / 3) % 2, 1);
        TLattice graded = randomLattice(rng, Coord(-8, 16, 0), 16, counts, 20 + 3 * trial);
        graded.balance();
        // Refine a graded octree further (as the fitter's loop does), then grade it again in
        // full and from the new nodes only.
        TLattice full = graded;
        const size_t firstNew = full.nodes().size();
        for (int s = 0; s < 6 + trial; ++s) {
            std::vector<int32_t> leaves;
            for (size_t n = 0; n < full.nodes().size(); ++n)
                if (full.nodes()[n].isLeaf() && full.nodes()[n].size > 1) leaves.push_back(int32_t(n));
            full.split(leaves[std::uniform_int_distribution<size_t>(0, leaves.size() - 1)(rng)]);
        }
        TLattice part = full;
        const size_t fullSplits = full.balance();
        const size_t partSplits = part.balance(firstNew);
        EXPECT_EQ(partSplits, fullSplits);
        total += fullSplits;
        ASSERT_EQ(leafSet(part), leafSet(full));
        // Graded, checked by brute force: leaves whose closed boxes touch differ at most 2x.
        const auto leaves = leafSet(part);
        for (size_t i = 0; i < leaves.size(); ++i)
            for (size_t j = 0; j < leaves.size(); ++j) {
                bool touch = true;
                for (int a = 0; a < 3; ++a)
                    touch = touch && leaves[i].first[a] <= leaves[j].first[a] + leaves[j].second &&
                            leaves[j].first[a] <= leaves[i].first[a] + leaves[i].second;
                if (touch) EXPECT_LE(leaves[i].second, 2 * leaves[j].second);
            }
        part.build();
        const auto errs = part.validate();
        EXPECT_TRUE(errs.empty()) << errs.front();
    }
    EXPECT_GT(total, 12u); // the refinements needed grading
}

TEST(TestTLattice, FindAnchorNearAgreesWithFindAnchor)
{
    std::mt19937_64 rng(17);
    for (int trial = 0; trial < 5; ++trial) {
        const TLattice lat = randomLattice(rng, Coord(-8, 4, 0), 8, Coord(2, 1, 2), 30 + 40 * trial);
        const lattice::IntBox dom = lat.domain();
        size_t hint = 0;
        for (int q = 0; q < 4000; ++q) {
            Coord p;
            if (q % 2) {
                p = lat.anchors()[rng() % lat.anchorCount()].position; // an anchor (maybe phantom-backed)
            } else {
                for (int a = 0; a < 3; ++a)
                    p[a] = dom.lo[a] - 1 + int32_t(rng() % uint64_t(dom.hi[a] - dom.lo[a] + 3)); // may miss
            }
            if (q % 7 == 0) hint = rng() % (lat.anchorCount() + 5); // arbitrary, also past the end
            const int64_t want = lat.findAnchor(p);
            ASSERT_EQ(lat.findAnchorNear(p, hint), want) << "trial " << trial << " query " << q;
            EXPECT_LT(hint, lat.anchorCount());
            if (want >= 0) EXPECT_FALSE(lat.anchors()[size_t(want)].isPhantom());
        }
    }
}
