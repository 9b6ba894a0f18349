// SPDX-License-Identifier: Apache-2.0
/// @file TestRegionGrowing.cc
/// @brief Classification against known ground truth: nested features, a band between two
/// materials with overlapping thresholds, a missed feature recovered by a seed.
#include <tsvdb/Exception.h>
#include <tsvdb/classify/RegionGrowing.h>

#include <gtest/gtest.h>

#include <cmath>

using namespace tsvdb;
using openvdb::Coord;

namespace {

double sigmoid(double x) { return 1.0 / (1.0 + std::exp(-x / 0.6)); }

/// Procedural volume on [0, 64)^3: an organ (value 1, radius 16 at (24, 32, 32)) with a
/// nested core (value 2, radius 7), and a separate box of value 1; smooth interfaces.
struct Phantom {
    openvdb::FloatGrid::Ptr grid = openvdb::FloatGrid::create(0.0f);
    // ground truth: 0 none, 1 organ, 2 core, 3 box
    static int truth(const Coord& c)
    {
        const double r = (c.asVec3d() - openvdb::Vec3d(24, 32, 32)).length();
        if (r < 7.0) return 2;
        if (r < 16.0) return 1;
        if (c[0] >= 46 && c[0] <= 58 && c[1] >= 20 && c[1] <= 44 && c[2] >= 20 && c[2] <= 44) return 3;
        return 0;
    }
    Phantom()
    {
        auto acc = grid->getAccessor();
        for (int x = 0; x < 64; ++x)
            for (int y = 0; y < 64; ++y)
                for (int z = 0; z < 64; ++z) {
                    const double r = (openvdb::Vec3d(x, y, z) - openvdb::Vec3d(24, 32, 32)).length();
                    double v = sigmoid(16.0 - r) + sigmoid(7.0 - r);
                    const double box = sigmoid(x - 45.5) * sigmoid(58.5 - x) * sigmoid(y - 19.5) * sigmoid(44.5 - y) *
                                       sigmoid(z - 19.5) * sigmoid(44.5 - z);
                    v += box;
                    acc.setValue(Coord(x, y, z), float(v));
                }
    }
    double accuracy(const openvdb::Int32Grid& labels, const int map[4]) const
    {
        auto lacc = labels.getConstAccessor();
        uint64_t right = 0, total = 0;
        for (int x = 0; x < 64; ++x)
            for (int y = 0; y < 64; ++y)
                for (int z = 0; z < 64; ++z) {
                    const Coord c(x, y, z);
                    const int t = truth(c);
                    const int l = lacc.getValue(c);
                    if (t == 0 && l == 0) continue; // count the voxels that matter: features
                    ++total;
                    right += (l == map[t]) ? 1 : 0;
                }
        return double(right) / double(total);
    }
};

} // namespace

TEST(TestRegionGrowing, NestedFeaturesAndAMissedFeatureRecoveredByASeed)
{
    openvdb::initialize();
    Phantom ph;
    std::vector<classify::Feature> f;
    f.push_back(classify::parseFeature("organ:0.5:2.6:24,32,43"));
    f.push_back(classify::parseFeature("core:1.5:2.6:24,32,32"));
    f.push_back(classify::parseFeature("box:0.5:1.5:5,5,5")); // seed in empty space: box missed
    const int map[4] = {0, 1, 2, 3};
    classify::Classification c = classify::classify(*ph.grid, f);
    ASSERT_EQ(c.features[2].rejectedSeeds.size(), 1u);
    EXPECT_EQ(c.features[2].labelled, 0u);
    const double before = ph.accuracy(*c.labels, map);
    EXPECT_LT(before, 0.9);
    // The core lies inside the organ: it keeps its voxels.
    EXPECT_GT(c.overlapVoxels, 1000u);
    EXPECT_GT(c.features[1].labelled, 1300u);

    f[2].seeds.push_back(Coord(52, 32, 32)); // add a seed inside the box
    c = classify::classify(*ph.grid, f);
    const double after = ph.accuracy(*c.labels, map);
    EXPECT_GE(after, 0.99) << "accuracy " << after;
    EXPECT_NEAR(double(c.features[2].labelled), 13.0 * 25 * 25, 13.0 * 25 * 25 * 0.04); // box edges blur below 0.5
    EXPECT_EQ(c.labels->transform(), ph.grid->transform());
    // Deterministic for any thread count.
    const classify::Classification serial = classify::classify(*ph.grid, f, false);
    EXPECT_EQ(serial.labels->activeVoxelCount(), c.labels->activeVoxelCount());
    auto a = serial.labels->getConstAccessor();
    for (auto it = c.labels->tree().cbeginValueOn(); it; ++it) ASSERT_EQ(a.getValue(it.getCoord()), *it);
}

TEST(TestRegionGrowing, OverlappingBandIsSplitByErosion)
{
    // Two slabs, value 1 for x < 32 and 2 for x >= 32, with a ramp 8 voxels wide between:
    // thresholds [0.5, 1.75] and [1.25, 2.5] both claim the ramp's middle; erosion splits it
    // at x = 31.5 (the ramp's centre).
    auto g = openvdb::FloatGrid::create(0.0f);
    auto acc = g->getAccessor();
    for (int x = 0; x < 64; ++x)
        for (int y = 0; y < 8; ++y)
            for (int z = 0; z < 8; ++z) {
                const double t = std::min(1.0, std::max(0.0, (x - 27.5) / 8.0));
                acc.setValue(Coord(x, y, z), float(1.0 + t));
            }
    const classify::Classification c = classify::classify(
        *g, {classify::parseFeature("low:0.5:1.75:2,4,4"), classify::parseFeature("high:1.25:2.5:60,4,4")});
    EXPECT_GT(c.overlapVoxels, 0u);
    auto l = c.labels->getConstAccessor();
    for (int x = 0; x < 64; ++x) EXPECT_EQ(l.getValue(Coord(x, 4, 4)), x < 32 ? 1 : 2) << "x = " << x;
}

TEST(TestRegionGrowing, BadFeatureSpecs)
{
    for (const char* bad : {"", "a:1:2", "a:2:1:0,0,0", "a:x:2:0,0,0", "a:0:1:0,0", "a:0:1:", ":0:1:0,0,0", "a:0:1:0.5,0,0"})
        EXPECT_THROW(classify::parseFeature(bad), ValueError) << bad;
    const classify::Feature f = classify::parseFeature("bone:100:300:1,2,3;4,5,6");
    EXPECT_EQ(f.name, "bone");
    ASSERT_EQ(f.seeds.size(), 2u);
    EXPECT_EQ(f.seeds[1], Coord(4, 5, 6));
}
