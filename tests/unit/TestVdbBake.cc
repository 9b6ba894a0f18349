// SPDX-License-Identifier: Apache-2.0
/// @file TestVdbBake.cc
/// @brief Baking models into grids: values at any resolution equal direct model evaluation,
/// gradients equal finite differences of the model, reference-grid sampling hits exactly
/// its active voxels.
#include <tsvdb/Exception.h>
#include <tsvdb/io/VdbBake.h>

#include <gtest/gtest.h>

#include <random>

using namespace tsvdb;
using lattice::Coord;
using lattice::TLattice;
using model::Attribute;
using model::AttributeType;
using model::TSplineVolume;
using openvdb::Vec3d;

namespace {

TSplineVolume smoothModel()
{
    TSplineVolume m(Coord(0), 16, Coord(2, 2, 2));
    openvdb::math::Mat4d xf = openvdb::math::Mat4d::identity();
    xf.setToScale(Vec3d(0.5));
    xf.setTranslation(Vec3d(1.0, -2.0, 0.25));
    m.setIndexToWorld(xf);
    TLattice lat = m.makeLattice();
    lat.refineUniform(4);
    for (size_t n = 0; n < lat.nodes().size(); ++n) // one finer cell: T-junctions around it
        if (lat.nodes()[n].isLeaf() && lat.nodes()[n].origin == Coord(8, 8, 8)) {
            lat.split(int32_t(n));
            break;
        }
    lat.build();
    std::vector<double> cv(lat.anchorCount());
    for (size_t a = 0; a < cv.size(); ++a) {
        const Vec3d g = lat.greville(a);
        cv[a] = std::sin(0.2 * g[0]) * std::cos(0.15 * g[1]) + 0.01 * g[2];
    }
    m.addAttribute(Attribute("density", AttributeType::Float, lat, {0.0}, cv, model::Precision::Float64));
    for (int x = 0; x < 4; ++x)
        for (int y = 0; y < 3; ++y) m.activeBlocks().setActive(openvdb::Coord(x, y, 1));
    return m;
}

} // namespace

TEST(TestVdbBake, ScaledBakeEqualsModelEvaluation)
{
    openvdb::initialize();
    const TSplineVolume m = smoothModel();
    io::BakeOptions o;
    o.scale = 2.0;
    o.backgroundTolerance = 0.0;
    o.gradient = true;
    const openvdb::GridPtrVec g = io::bakeAttribute(m, 0, o);
    ASSERT_EQ(g.size(), 2u);
    auto f = openvdb::GridBase::grid<openvdb::FloatGrid>(g[0]);
    auto gr = openvdb::GridBase::grid<openvdb::Vec3SGrid>(g[1]);
    ASSERT_TRUE(f && gr);
    EXPECT_EQ(f->getName(), "density");
    EXPECT_NEAR(f->voxelSize()[0], 0.25, 1e-12);
    // Active blocks: 12 blocks of 8^3 model voxels -> 12 * 16^3 output voxels.
    EXPECT_EQ(f->activeVoxelCount(), openvdb::Index64(12 * 16 * 16 * 16));
    std::mt19937_64 rng(7);
    std::vector<openvdb::Coord> on;
    for (auto it = f->tree().cbeginValueOn(); it; ++it) on.push_back(it.getCoord());
    auto acc = f->getConstAccessor();
    auto gacc = gr->getConstAccessor();
    int tested = 0;
    for (int i = 0; i < 1000 && tested < 300; ++i) {
        const openvdb::Coord c = on[std::uniform_int_distribution<size_t>(0, on.size() - 1)(rng)];
        const Vec3d w = f->transform().indexToWorld(c);
        // Finite differences need both sides inside the active blocks and the domain.
        bool interior = true;
        for (int a = 0; a < 3; ++a)
            for (double sgn : {-1.0, 1.0}) {
                Vec3d p = w;
                p[a] += sgn * 1e-3;
                const Vec3d pi = m.worldToIndex(p);
                interior = interior && m.isActiveAt(pi) && m.isActiveAt(m.worldToIndex(w)) &&
                           pi[0] > 0 && pi[1] > 0 && pi[2] > 0 && pi[0] < 32 && pi[1] < 32 && pi[2] < 32;
            }
        const Vec3d wi = m.worldToIndex(w);
        for (int a = 0; a < 3; ++a) interior = interior && std::abs(wi[a] - std::round(wi[a] + 0.5) + 0.5) > 1e-3;
        if (!interior) continue;
        ++tested;
        model::EvalResult r;
        ASSERT_TRUE(m.evalWorld(0, w, 1, r));
        EXPECT_NEAR(acc.getValue(c), r.value[0], 1e-6);
        // Gradient against central differences of the model in world space.
        const double h = 1e-4;
        for (int a = 0; a < 3; ++a) {
            Vec3d p = w, q = w;
            p[a] += h;
            q[a] -= h;
            model::EvalResult rp, rq;
            m.evalWorld(0, p, 0, rp);
            m.evalWorld(0, q, 0, rq);
            EXPECT_NEAR(gacc.getValue(c)[a], (rp.value[0] - rq.value[0]) / (2 * h), 2e-4) << c << " axis " << a;
        }
    }
    EXPECT_GT(tested, 100);
    // Outside the active blocks nothing is written.
    EXPECT_FALSE(acc.isValueOn(openvdb::Coord(0, 0, 0)));
}

TEST(TestVdbBake, LikeSamplesExactlyTheReferenceVoxels)
{
    openvdb::initialize();
    const TSplineVolume m = smoothModel();
    auto ref = openvdb::FloatGrid::create(0.0f);
    ref->setTransform(m.transform());
    auto racc = ref->getAccessor();
    std::mt19937_64 rng(9);
    for (int i = 0; i < 500; ++i)
        racc.setValue(openvdb::Coord(std::uniform_int_distribution<int>(0, 31)(rng), std::uniform_int_distribution<int>(0, 23)(rng),
                                     std::uniform_int_distribution<int>(8, 15)(rng)),
                      1.0f);
    io::BakeOptions o;
    o.like = ref;
    const openvdb::GridPtrVec g = io::bakeAttribute(m, 0, o);
    auto f = openvdb::GridBase::grid<openvdb::FloatGrid>(g[0]);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->activeVoxelCount(), ref->activeVoxelCount());
    auto acc = f->getConstAccessor();
    for (auto it = ref->tree().cbeginValueOn(); it; ++it) {
        ASSERT_TRUE(acc.isValueOn(it.getCoord()));
        model::EvalResult r;
        m.evalIndex(0, it.getCoord().asVec3d(), 0, r);
        EXPECT_NEAR(acc.getValue(it.getCoord()), r.value[0], 1e-6);
    }
}

TEST(TestVdbBake, BadScaleIsRejected)
{
    const TSplineVolume m = smoothModel();
    io::BakeOptions o;
    o.scale = 0.0;
    EXPECT_THROW(io::bakeAttribute(m, 0, o), ValueError);
}
