// SPDX-License-Identifier: Apache-2.0
// Models of materials: the split (against a plain flood fill), the fit of one part per
// material (errors measured here, at every voxel, from the grids), the file and the renderer.
#include <tsvdb/tsvdb.h>

#include <tsvdb/sample/ProceduralVolume.h>

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <deque>
#include <map>
#include <set>

using namespace tsvdb;
using openvdb::Coord;

namespace {

/// A 24^3 box of three materials: a smooth lower part (z < 10), a smooth upper part, and a
/// constant slab (z in [10, 13]) between them; and a 2-voxel speck of another value inside
/// the lower part, too small to be a material.
openvdb::FloatGrid::Ptr threeMaterials()
{
    openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
    g->setName("density");
    auto acc = g->getAccessor();
    for (int i = 0; i < 24; ++i)
        for (int j = 0; j < 24; ++j)
            for (int k = 0; k < 24; ++k) {
                float v;
                if (k >= 10 && k <= 13) v = 0.9f;
                else if (k < 10) v = 0.3f + 0.01f * float(i) + 0.005f * float(j);
                else v = 0.5f + 0.1f * std::sin(0.2f * float(i + k));
                if (k == 4 && j == 5 && (i == 6 || i == 7)) v = 0.95f; // the speck
                acc.setValue(Coord(i, j, k), v);
            }
    return g;
}

/// Connected regions of the active voxels of @a g without a jump of @a jump * range between
/// face neighbours: a breadth-first flood fill over a dense array (the reference).
std::map<Coord, int> floodFill(const openvdb::FloatGrid& g, double range, double jump)
{
    std::map<Coord, int> region;
    auto acc = g.getConstAccessor();
    int next = 0;
    for (auto it = g.cbeginValueOn(); it; ++it) {
        const Coord start = it.getCoord();
        if (region.count(start)) continue;
        std::deque<Coord> q{start};
        region[start] = next;
        while (!q.empty()) {
            const Coord p = q.front();
            q.pop_front();
            for (int a = 0; a < 3; ++a)
                for (int s = -1; s <= 1; s += 2) {
                    Coord n = p;
                    n[a] += s;
                    if (!acc.isValueOn(n) || region.count(n)) continue;
                    if (std::abs(double(acc.getValue(n)) - double(acc.getValue(p))) >= jump * range) continue;
                    region[n] = next;
                    q.push_back(n);
                }
        }
        ++next;
    }
    return region;
}

} // namespace

TEST(TestMaterials, TheSplitIsTheFloodFillsRegionsWithSpecksJoined)
{
    openvdb::initialize();
    const openvdb::FloatGrid::Ptr g = threeMaterials();
    const double range = 0.95; // values in [0.3, 0.95], background 0
    const std::map<Coord, int> ref = floodFill(*g, range, 0.1);
    std::map<int, size_t> refSize;
    for (const auto& kv : ref) ++refSize[kv.second];
    ASSERT_EQ(refSize.size(), 4u); // three materials and the speck

    openvdb::MaskTree topology(g->tree(), false, openvdb::TopologyCopy());
    for (bool threaded : {false, true}) {
        fit::MaterialOptions mo;
        mo.threaded = threaded;
        const fit::MaterialSplit split = fit::segmentMaterials({g}, {range}, topology, mo);
        EXPECT_EQ(split.regions, 4u);
        EXPECT_EQ(split.largeRegions, 3u);
        ASSERT_EQ(split.count, 3);
        ASSERT_TRUE(split.labels);
        // Same label exactly where the reference has the same large region; the speck takes the
        // label of the region around it.
        std::map<int, int> labelOf; // reference region -> label
        for (const auto& kv : ref) {
            const int l = int(split.labels->getValue(kv.first));
            ASSERT_GE(l, 1);
            ASSERT_LE(l, 3);
            if (refSize[kv.second] < mo.minVoxels) continue;
            const auto f = labelOf.emplace(kv.second, l);
            EXPECT_EQ(f.first->second, l) << "a region with two labels at " << kv.first;
        }
        std::set<int> labels;
        for (const auto& kv : labelOf) labels.insert(kv.second);
        EXPECT_EQ(labels.size(), 3u); // distinct regions, distinct labels
        EXPECT_EQ(split.labels->getValue(Coord(6, 5, 4)), split.labels->getValue(Coord(3, 3, 3)));
        uint64_t total = 0;
        for (uint64_t v : split.voxels) total += v;
        EXPECT_EQ(total, ref.size());
        EXPECT_EQ(split.labels->getValue(Coord(30, 30, 30)), 0);
    }
}

TEST(TestMaterials, ARampIsNoMaterialInterface)
{
    openvdb::initialize();
    // A fog-like ball: 1 inside, falling to 0 over 3 voxels, as vdb_tool's ls2fog gives; every
    // ramp voxel differs from its neighbours by about a third of the range.
    openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
    auto acc = g->getAccessor();
    for (int i = -20; i <= 20; ++i)
        for (int j = -20; j <= 20; ++j)
            for (int k = -20; k <= 20; ++k) {
                const double d = 16.0 - std::sqrt(double(i * i + j * j + k * k));
                if (d > 0) acc.setValue(Coord(i, j, k), float(std::min(1.0, d / 3.0)));
            }
    openvdb::MaskTree topology(g->tree(), false, openvdb::TopologyCopy());
    const fit::MaterialSplit split = fit::segmentMaterials({g}, {1.0}, topology);
    EXPECT_GT(split.regions, 100u);
    EXPECT_EQ(split.count, 0);
    EXPECT_FALSE(split.labels);
    FitOptions fo;
    fo.maxIterations = 1;
    EXPECT_EQ(fitGrid(*g, fo).activeBlocks().materialCount(), 0); // auto: one spline
}

namespace {

/// The largest |model - grid| over every voxel of the grids' active bounding box, background
/// included, in fractions of @a range; and the worst point's distance to the background.
double maxError(const TSplineVolume& m, const openvdb::GridPtrVec& grids, const std::string& name, double range)
{
    double worst = 0.0;
    for (const auto& gb : grids) {
        if (gb->getName() != name) continue;
        openvdb::CoordBBox bb = gb->evalActiveVoxelBoundingBox();
        bb.expand(2);
        const size_t ai = m.attributeIndex(name);
        std::vector<openvdb::Vec3d> pts;
        for (auto c = bb.begin(); c; ++c) pts.push_back((*c).asVec3d());
        std::vector<model::EvalResult> r(pts.size());
        m.evalIndexBatch(ai, pts.data(), pts.size(), 0, r.data());
        if (auto f = openvdb::GridBase::grid<openvdb::FloatGrid>(gb)) {
            auto acc = f->getConstAccessor();
            for (size_t i = 0; i < pts.size(); ++i)
                worst = std::max(worst, std::abs(r[i].value[0] - acc.getValue(Coord::round(pts[i]))) / range);
        } else if (auto v = openvdb::GridBase::grid<openvdb::Vec3SGrid>(gb)) {
            auto acc = v->getConstAccessor();
            for (size_t i = 0; i < pts.size(); ++i)
                for (int c = 0; c < 3; ++c)
                    worst = std::max(worst, std::abs(r[i].value[c] - acc.getValue(Coord::round(pts[i]))[c]) / range);
        }
    }
    return worst;
}

struct Fitted {
    openvdb::GridPtrVec grids;
    TSplineVolume materials, single;
};

const Fitted& procedural()
{
    static const Fitted f = [] {
        openvdb::initialize();
        sample::ProceduralVolume pv;
        pv.size = 40;
        openvdb::GridPtrVec g = pv.makeGrids();
        FitOptions fo;
        TSplineVolume mat = fitGrids(g, fo); // auto splits the sample
        fo.materials = FitOptions::Materials::Off;
        TSplineVolume one = fitGrids(g, fo);
        return Fitted{g, std::move(mat), std::move(one)};
    }();
    return f;
}

} // namespace

TEST(TestMaterials, EachMaterialsPartMeetsTheToleranceAtEveryVoxel)
{
    const Fitted& f = procedural();
    const TSplineVolume& m = f.materials;
    ASSERT_EQ(m.activeBlocks().materialCount(), 4); // matrix below and above the slab, slab, sphere
    EXPECT_EQ(m.partCount(), 4u);
    EXPECT_TRUE(m.activeBlocks().hasVoxelMask());
    // The ranges include the background (0): opacity [0, 0.9], colour [0, 1].
    EXPECT_LE(maxError(m, f.grids, "opacity", 0.9), 0.01 + 1e-6);
    EXPECT_LE(maxError(m, f.grids, "Cd", 1.0), 0.01 + 1e-6);
    for (size_t i = 0; i < m.attributeCount(); ++i) {
        const model::FitStats s = m.fitStats(i), one = f.single.fitStats(i);
        EXPECT_EQ(s.sampleCount, one.sampleCount);
        EXPECT_TRUE(s.toleranceReached);
        EXPECT_LE(s.maxError, 0.01);
        // The interfaces take no control points: fewer than one spline needs (far fewer at
        // the sample's usual sizes, where the interfaces' nets are most of a model).
        EXPECT_LT(s.controlPoints, one.controlPoints) << m.attribute(i).name();
        size_t cps = 0;
        for (size_t k = 0; k < m.partCount(); ++k) cps += m.part(i, k).lattice().anchorCount();
        EXPECT_EQ(cps, s.controlPoints);
    }
    EXPECT_LT(3 * io::serializeModel(m).size(), 2 * io::serializeModel(f.single).size());
}

TEST(TestMaterials, TheFileHoldsTheLabelsAndTheParts)
{
    const TSplineVolume& m = procedural().materials;
    const std::vector<uint8_t> bytes = io::serializeModel(m);
    EXPECT_EQ(io::formatVersion(bytes.data(), bytes.size(), "m.ts"), 4u);
    io::WriteOptions v3;
    v3.version = 3;
    EXPECT_THROW(io::serializeModel(m, v3), ValueError);
    const TSplineVolume r = io::deserializeModel(bytes.data(), bytes.size(), "m.ts");
    EXPECT_TRUE(r.activeBlocks() == m.activeBlocks());
    EXPECT_EQ(r.activeBlocks().materialCount(), 4);
    ASSERT_EQ(r.partCount(), m.partCount());
    EXPECT_EQ(io::serializeModel(r), bytes);
    // The same values at the voxels and between them, interfaces included, to @a tol.
    std::mt19937_64 rng(5);
    std::uniform_real_distribution<double> u(4.0, 36.0);
    auto expectSameValues = [&](const TSplineVolume& other, double tol) {
        for (int n = 0; n < 2000; ++n) {
            const openvdb::Vec3d p(u(rng), u(rng), u(rng));
            for (size_t a = 0; a < m.attributeCount(); ++a) {
                model::EvalResult x, y;
                m.evalIndex(a, p, 0, x);
                other.evalIndex(a, p, 0, y);
                for (int c = 0; c < m.attribute(a).channels(); ++c) ASSERT_NEAR(x.value[c], y.value[c], tol) << p;
            }
        }
    };
    // The same control values; the Bezier sums may round differently (float coefficients).
    expectSameValues(r, 1e-6);
    // A cut file is refused, not misread.
    for (size_t n = 0; n < bytes.size(); n += bytes.size() / 40 + 1)
        EXPECT_THROW(io::deserializeModel(bytes.data(), n, "cut.ts"), FormatError);
    // Read for evaluation only (what tsrender reads): the same field to the bricks' bound.
    io::ReadOptions ro;
    ro.extraction = model::Extraction::Bricks;
    ro.evaluationOnly = true;
    const TSplineVolume e = io::deserializeModel(bytes.data(), bytes.size(), "m.ts", ro);
    expectSameValues(e, 1e-3);
}

TEST(TestMaterials, AModelOfMaterialsRendersTheSameForAnyThreadCount)
{
    const TSplineVolume& m = procedural().materials;
    RenderOptions ro;
    ro.settings.shading = render::Shading::Emission;
    ro.frame = true;
    ro.camera.width = 64;
    ro.camera.height = 48;
    const render::Image a = renderImage(m, ro);
    ro.threaded = false;
    const render::Image b = renderImage(m, ro);
    ASSERT_EQ(a.rgba.size(), b.rgba.size());
    EXPECT_TRUE(a.rgba == b.rgba);
    double alpha = 0.0;
    for (size_t i = 3; i < a.rgba.size(); i += 4) alpha += a.rgba[i];
    EXPECT_GT(alpha, 0.05 * double(a.rgba.size() / 4)); // the object covers part of the frame
    // Against the one-spline model of the same data: the same picture.
    ro.threaded = true;
    const render::Image c = renderImage(procedural().single, ro);
    double se = 0.0;
    for (size_t i = 0; i < a.rgba.size(); ++i) se += (a.rgba[i] - c.rgba[i]) * (a.rgba[i] - c.rgba[i]);
    const double psnr = 10.0 * std::log10(double(a.rgba.size()) / std::max(se, 1e-30));
    EXPECT_GT(psnr, 35.0);
}

TEST(TestMaterials, LabelsAreChecked)
{
    model::ActiveBlocks ab;
    model::LabelTree t(0);
    t.setValueOn(Coord(1, 2, 3), 3);
    EXPECT_THROW(ab.setLabels(t, 2), ValueError); // a label above the count
    t.setValueOn(Coord(1, 2, 4), 0);
    EXPECT_THROW(ab.setLabels(t, 3), ValueError); // an active 0
    t.setValueOff(Coord(1, 2, 4), 0);
    ab.setLabels(t, 3);
    EXPECT_EQ(ab.materialCount(), 3);
    EXPECT_EQ(ab.labelAt(Coord(1, 2, 3)), 3);
    EXPECT_EQ(ab.labelAt(Coord(1, 2, 4)), 0);
    EXPECT_TRUE(ab.isVoxelActive(Coord(1, 2, 3)));
    EXPECT_FALSE(ab.isVoxelActive(Coord(1, 2, 4)));
    TSplineVolume m(Coord(0), 8, Coord(1));
    m.activeBlocks() = ab;
    EXPECT_THROW(m.addAttribute(model::Attribute("a", model::AttributeType::Float, m.makeLattice(), {0.0})),
                 ValueError); // three parts needed
}
