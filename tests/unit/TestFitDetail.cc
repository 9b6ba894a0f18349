// SPDX-License-Identifier: Apache-2.0
// The fit's shared helpers (fit/FitDetail.h) against brute force: the coupled anchors of
// every anchor (those whose open support boxes overlap), by the indexed search and by the
// root lists, as sets.
#include "TestUtil.h"

#include <tsvdb/fit/FitDetail.h>

#include <gtest/gtest.h>

#include <algorithm>
#include <random>
#include <vector>

using namespace tsvdb;
using namespace tsvdb::test;
using tsvdb::fit::detail::CoupledAnchors;

namespace {

/// Every anchor b (b <= a with @a lowerOnly) whose open support overlaps a's, ascending.
std::vector<uint32_t> bruteCoupled(const TLattice& lat, size_t a, bool lowerOnly)
{
    std::vector<uint32_t> out;
    const lattice::IntBox& sa = lat.support(a);
    for (size_t b = 0; b < (lowerOnly ? a + 1 : lat.anchorCount()); ++b) {
        const lattice::IntBox& sb = lat.support(b);
        bool overlap = true;
        for (int ax = 0; ax < 3; ++ax)
            overlap = overlap && std::max(sa.lo[ax], sb.lo[ax]) < std::min(sa.hi[ax], sb.hi[ax]);
        if (overlap) out.push_back(uint32_t(b));
    }
    return out;
}

/// A lattice refined to 1-voxel cells in a random box, then split at random elsewhere: most
/// anchors small (1-voxel spacing), with T-junctions, domain faces and phantoms around them.
TLattice mostlyFine(std::mt19937_64& rng, const Coord& origin, int rootSize, const Coord& counts, int splits)
{
    TLattice lat(origin, rootSize, counts);
    const lattice::IntBox d = lat.domain();
    lattice::IntBox fine;
    for (int a = 0; a < 3; ++a) {
        const int32_t ext = d.hi[a] - d.lo[a];
        fine.lo[a] = d.lo[a] + std::uniform_int_distribution<int32_t>(0, ext / 3)(rng);
        fine.hi[a] = d.hi[a] - std::uniform_int_distribution<int32_t>(0, ext / 3)(rng);
    }
    for (bool again = true; again;) {
        again = false;
        for (size_t n = 0; n < lat.nodes().size(); ++n) {
            const auto& node = lat.nodes()[n];
            if (!node.isLeaf() || node.size <= 1) continue;
            const lattice::IntBox b = node.box();
            bool meets = true;
            for (int a = 0; a < 3; ++a) meets = meets && b.lo[a] < fine.hi[a] && fine.lo[a] < b.hi[a];
            if (!meets) continue;
            lat.split(int32_t(n));
            again = true;
        }
    }
    for (int s = 0; s < splits; ++s) {
        std::vector<int32_t> leaves;
        for (size_t n = 0; n < lat.nodes().size(); ++n)
            if (lat.nodes()[n].isLeaf() && lat.nodes()[n].size > 1) leaves.push_back(int32_t(n));
        if (leaves.empty()) break;
        lat.split(leaves[std::uniform_int_distribution<size_t>(0, leaves.size() - 1)(rng)]);
    }
    lat.build();
    return lat;
}

} // namespace

TEST(TestFitDetail, CoupledAnchorsAreThoseWhoseSupportsOverlap)
{
    std::mt19937_64 rng(11);
    struct Config {
        Coord origin;
        int rootSize;
        Coord counts;
        int splits;
        bool fine;
    };
    const Config configs[] = {
        {Coord(0), 4, Coord(3, 2, 3), 20, true},     {Coord(-5, 3, -17), 8, Coord(2, 2, 2), 40, true},
        {Coord(1, -2, 0), 2, Coord(5, 4, 3), 0, true}, {Coord(0), 16, Coord(1, 2, 1), 30, true},
        {Coord(7, 0, -3), 4, Coord(3, 3, 2), 25, false}, // coarse: the root lists alone
    };
    int indexed = 0, offCentre = 0;
    for (const Config& cf : configs) {
        const TLattice lat = cf.fine ? mostlyFine(rng, cf.origin, cf.rootSize, cf.counts, cf.splits)
                                     : randomLattice(rng, cf.origin, cf.rootSize, cf.counts, cf.splits);
        for (size_t a = 0; a < lat.anchorCount(); ++a) {
            const lattice::IntBox& sb = lat.support(a);
            bool four = true, centred = true;
            for (int ax = 0; ax < 3; ++ax) {
                four = four && sb.hi[ax] - sb.lo[ax] == 4;
                centred = centred && sb.lo[ax] == lat.anchors()[a].position[ax] - 2;
            }
            offCentre += four && !centred;
        }
        for (bool threaded : {false, true}) {
            const CoupledAnchors coupled(lat, threaded);
            indexed += coupled.indexed();
            EXPECT_EQ(coupled.indexed(), cf.fine) << "root " << cf.rootSize;
            CoupledAnchors::Scratch scratch;
            for (size_t a = 0; a < lat.anchorCount(); ++a)
                for (bool lowerOnly : {true, false}) {
                    std::vector<uint32_t> got;
                    coupled.forEach(a, lowerOnly, scratch, [&](uint32_t b) { got.push_back(b); });
                    const size_t n = got.size();
                    std::sort(got.begin(), got.end());
                    ASSERT_EQ(std::unique(got.begin(), got.end()) - got.begin(), ptrdiff_t(n)) << "anchor " << a << " twice";
                    ASSERT_EQ(got, bruteCoupled(lat, a, lowerOnly))
                        << "anchor " << a << " lowerOnly " << lowerOnly << " root " << cf.rootSize;
                    std::vector<uint32_t> plain; // the root lists' walk, without the arrays
                    fit::detail::forEachCoupled(lat, a, lowerOnly, [&](uint32_t b) { plain.push_back(b); });
                    std::sort(plain.begin(), plain.end());
                    ASSERT_EQ(got, plain) << "anchor " << a;
                }
        }
    }
    EXPECT_GE(indexed, 8);
    // Supports of edge 4 that are not centred on their anchor (near the faces and T-junctions)
    // are small but not unit anchors (CoupledAnchors' test-free path must not take them).
    EXPECT_GT(offCentre, 0);
}
