// SPDX-License-Identifier: Apache-2.0
/// @file TestApi.cc
/// @brief The one-call API (tsvdb.h) and ModelSampler: fitGrid gives the model of the
/// step-by-step set-up and meets its tolerance at every voxel (checked voxel by voxel here);
/// the sampler resamples a grid like the ts2vdb bake and its gradients match finite
/// differences; bake into another transform equals sampling; cancellation stops fits and
/// renders; framing puts the whole volume in view.
#include <tsvdb/tsvdb.h>

#include <openvdb/tools/LevelSetSphere.h>
#include <openvdb/tools/LevelSetUtil.h>
#include <openvdb/tree/LeafManager.h>

#include <gtest/gtest.h>
#include <tbb/parallel_for.h>

#include <atomic>
#include <cmath>
#include <functional>
#include <random>

using namespace tsvdb;
using openvdb::Vec3d;

namespace {

/// A fog sphere (values 0 outside to 1 inside over a 3-voxel ramp) of radius 5 world units at
/// voxel size 0.5, centred off the origin.
openvdb::FloatGrid::Ptr fogSphere()
{
    openvdb::initialize();
    auto g = openvdb::tools::createLevelSetSphere<openvdb::FloatGrid>(5.0f, openvdb::Vec3f(1.0f, -2.0f, 0.5f), 0.5f, 3.0f);
    openvdb::tools::sdfToFogVolume(*g);
    g->setName("density");
    return g;
}

FitOptions quickOptions()
{
    FitOptions o;
    o.tolerance = 0.01;
    return o;
}

/// The model's error at every sample of @a g (METHOD.md section 5: every voxel of a leaf,
/// inactive ones at the background, and every voxel of an active tile), as a fraction of the
/// value range with the background included (as the fit reports it), by one-point sampling.
double maxSampleError(const TSplineVolume& m, const openvdb::FloatGrid& g)
{
    ModelSampler<double> s(m, g.getName());
    std::vector<std::pair<openvdb::Coord, float>> samples;
    for (auto leaf = g.tree().cbeginLeaf(); leaf; ++leaf)
        for (openvdb::Index i = 0; i < openvdb::FloatTree::LeafNodeType::SIZE; ++i)
            samples.emplace_back(leaf->offsetToGlobalCoord(i), leaf->isValueOn(i) ? leaf->getValue(i) : g.background());
    for (auto v = g.cbeginValueOn(); v; ++v) {
        if (v.isVoxelValue()) continue;
        openvdb::CoordBBox bb;
        v.getBoundingBox(bb);
        for (auto c = bb.begin(); c; ++c) samples.emplace_back(*c, *v);
    }
    float lo = samples.front().second, hi = lo;
    for (const auto& q : samples) {
        lo = std::min(lo, q.second);
        hi = std::max(hi, q.second);
    }
    double worst = 0.0;
    for (const auto& q : samples) worst = std::max(worst, std::abs(s.isSample(q.first.asVec3d()) - double(q.second)));
    return worst / double(hi - lo);
}

} // namespace

TEST(TestApi, FitGridEqualsTheStepByStepFitAndMeetsItsTolerance)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const FitOptions o = quickOptions();
    const TSplineVolume m = fitGrid(*g, o);
    ASSERT_EQ(m.attributeCount(), 1u);
    EXPECT_EQ(m.attribute(0).name(), "density");
    EXPECT_EQ(m.meta("grid.density.value_type"), "float");
    EXPECT_EQ(m.meta("grid.density.class"), "fog volume");
    EXPECT_GT(m.attribute(0).quantisationStep(), 0.0); // compact coding by default
    EXPECT_EQ(m.activeVoxelCount(), g->activeVoxelCount());

    // The set-up by hand (what the one call replaces).
    std::unique_ptr<fit::SampleSource> src = fit::makeGridSource(g);
    lattice::Coord origin, counts;
    model::domainFor(src->bbox(), o.initialCell, origin, counts);
    TSplineVolume ref(origin, o.initialCell, counts);
    ref.setTransform(g->transform());
    ref.activeBlocks().setFromTopology(g->tree());
    const model::Attribute a = fit::fitAttribute("density", *src, {0.0}, ref, o);
    EXPECT_EQ(a.lattice().anchorCount(), m.attribute(0).lattice().anchorCount());
    EXPECT_EQ(a.controlValues(), m.attribute(0).controlValues());
    EXPECT_EQ(ref.domain().lo, m.domain().lo);
    EXPECT_EQ(ref.domain().hi, m.domain().hi);

    // The stored statistics, and an independent measurement voxel by voxel.
    const double err = maxSampleError(m, *g);
    EXPECT_LE(err, o.tolerance);
    EXPECT_NEAR(err, m.attribute(0).fitStats().maxError, 1e-6);
}

TEST(TestApi, FitGridRejectsBadGridsByName)
{
    openvdb::initialize();
    auto empty = openvdb::FloatGrid::create();
    empty->setName("nothing");
    try {
        fitGrid(*empty);
        FAIL() << "an empty grid was fitted";
    } catch (const ValueError& e) {
        EXPECT_NE(std::string(e.what()).find("'nothing'"), std::string::npos) << e.what();
    }
    auto ints = openvdb::Int32Grid::create();
    ints->setName("labels");
    ints->tree().setValue(openvdb::Coord(1), 3);
    EXPECT_THROW(fitGrid(*ints), ValueError);
    auto a = fogSphere(), b = fogSphere();
    b->setName("other");
    b->setTransform(openvdb::math::Transform::createLinearTransform(0.25));
    EXPECT_THROW(fitGrids(openvdb::GridPtrVec{a, b}), ValueError);
}

TEST(TestApi, SamplerResamplesAGridAsTheBakeDoesInParallel)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const TSplineVolume m = fitGrid(*g, quickOptions());
    // A grid of the same topology, its voxels set through per-thread copies of one sampler.
    openvdb::FloatGrid::Ptr out = openvdb::FloatGrid::create(0.0f);
    out->setTransform(g->transform().copy());
    out->tree().topologyUnion(g->tree());
    out->tree().voxelizeActiveTiles();
    const ModelSampler<float> proto(m, "density");
    const openvdb::math::Transform& xf = out->transform();
    openvdb::tree::LeafManager<openvdb::FloatTree> leaves(out->tree());
    tbb::parallel_for(leaves.leafRange(), [&](const openvdb::tree::LeafManager<openvdb::FloatTree>::LeafRange& r) {
        ModelSampler<float> s = proto;
        for (auto leaf = r.begin(); leaf; ++leaf)
            for (auto v = leaf->beginValueOn(); v; ++v) v.setValue(s.wsSample(xf.indexToWorld(v.getCoord())));
    });
    // ts2vdb's bake at the same voxels.
    io::BakeOptions bo;
    bo.like = g;
    const openvdb::GridPtrVec baked = io::bakeAttribute(m, 0, bo);
    const auto ref = openvdb::GridBase::grid<openvdb::FloatGrid>(baked[0]);
    ASSERT_TRUE(ref);
    EXPECT_EQ(ref->activeVoxelCount(), out->activeVoxelCount());
    auto acc = ref->getConstAccessor();
    size_t n = 0;
    for (auto v = out->cbeginValueOn(); v; ++v, ++n) {
        ASSERT_TRUE(acc.isValueOn(v.getCoord()));
        ASSERT_EQ(*v, acc.getValue(v.getCoord())) << v.getCoord();
    }
    EXPECT_EQ(n, g->activeVoxelCount());
    // And bake<FloatGrid>(like) of tsvdb.h.
    const openvdb::FloatGrid::Ptr b = bake<openvdb::FloatGrid>(m, "density", *g);
    EXPECT_EQ(b->activeVoxelCount(), out->activeVoxelCount());
    auto bacc = b->getConstAccessor();
    for (auto v = out->cbeginValueOn(); v; ++v) ASSERT_EQ(*v, bacc.getValue(v.getCoord()));
    EXPECT_EQ(b->getName(), "density");
    EXPECT_EQ(b->getGridClass(), openvdb::GRID_FOG_VOLUME);
}

TEST(TestApi, SamplerBatchesAndGradientsMatchPointsAndFiniteDifferences)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const TSplineVolume m = fitGrid(*g, quickOptions());
    ModelSampler<double> s(m, "density");
    std::mt19937_64 rng(7);
    std::uniform_real_distribution<double> u(-6.0, 6.0);
    std::vector<Vec3d> p(2000);
    for (auto& q : p) q = Vec3d(1.0 + u(rng), -2.0 + u(rng), 0.5 + u(rng));
    std::vector<double> v(p.size()), vb(p.size());
    std::vector<ModelSampler<double>::GradientType> gr(p.size());
    s.wsSample(p.data(), p.size(), v.data());
    s.wsGradient(p.data(), p.size(), gr.data(), vb.data());
    size_t checked = 0;
    for (size_t i = 0; i < p.size(); ++i) {
        EXPECT_EQ(v[i], s.wsSample(p[i]));
        EXPECT_EQ(vb[i], v[i]);
        const auto g1 = s.wsGradient(p[i]);
        EXPECT_EQ(g1, gr[i]);
        // Central differences in world units (h = 0.01 world = 0.02 voxels: the float
        // coefficients' rounding, about 1e-7, stays far below the tolerance), where the
        // stencil stays in the active region.
        const double h = 1e-2;
        bool active = true;
        for (int a = 0; a < 3; ++a)
            for (double sg : {-1.0, 1.0}) {
                Vec3d q = p[i];
                q[a] += sg * h;
                active = active && s.isActive(m.worldToIndex(q));
            }
        if (!active) continue;
        ++checked;
        for (int a = 0; a < 3; ++a) {
            Vec3d q0 = p[i], q1 = p[i];
            q0[a] -= h;
            q1[a] += h;
            const double fd = (s.wsSample(q1) - s.wsSample(q0)) / (2 * h);
            EXPECT_NEAR(g1[a], fd, 1e-3) << p[i] << " axis " << a;
        }
    }
    EXPECT_GT(checked, 500u);
    // Outside the active blocks: the background and a zero gradient.
    const Vec3d far(40.0, 40.0, 40.0);
    EXPECT_EQ(s.wsSample(far), 0.0);
    EXPECT_EQ(s.wsGradient(far), ModelSampler<double>::GradientType(0.0));
    // The wrong value type for the attribute.
    EXPECT_THROW(ModelSampler<openvdb::Vec3s>(m, "density"), ValueError);
    EXPECT_THROW(ModelSampler<float>(m, "colour"), LookupError);
}

TEST(TestApi, SamplerOfAnEvaluationOnlyReadEvaluatesItsBricks)
{
    // A model read for evaluation only (as tsrender and tsvdb.read(evaluation_only=True) read
    // it) holds bricks and no Bezier field: one-point and batched sampling both evaluate the
    // bricks (the model's own evalIndex, bit for bit), within the bricks' 16-bit rounding of
    // the full model's values.
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const TSplineVolume full = fitGrid(*g, quickOptions());
    const std::vector<uint8_t> bytes = io::serializeModel(full);
    io::ReadOptions ro;
    ro.extraction = model::Extraction::Bricks;
    ro.evaluationOnly = true;
    const TSplineVolume m = io::deserializeModel(bytes.data(), bytes.size(), "memory", ro);
    ASSERT_TRUE(m.attribute(0).isEvaluationOnly());
    ModelSampler<double> s(m, "density"), sf(full, "density");
    std::mt19937_64 rng(9);
    std::uniform_real_distribution<double> u(-6.0, 6.0);
    std::vector<Vec3d> p(3000);
    for (auto& q : p) q = Vec3d(1.0 + u(rng), -2.0 + u(rng), 0.5 + u(rng));
    std::vector<double> batch(p.size());
    std::vector<ModelSampler<double>::GradientType> gb(p.size());
    s.wsSample(p.data(), p.size(), batch.data());
    s.wsGradient(p.data(), p.size(), gb.data());
    double worst = 0.0;
    size_t inside = 0;
    for (size_t i = 0; i < p.size(); ++i) {
        const double v = s.wsSample(p[i]);
        EXPECT_EQ(v, batch[i]) << p[i];
        EXPECT_EQ(s.wsGradient(p[i]), gb[i]) << p[i];
        model::EvalResult r;
        if (m.evalIndex(0, m.worldToIndex(p[i]), 0, r)) {
            ++inside;
            EXPECT_EQ(v, r.value[0]) << p[i];
        }
        worst = std::max(worst, std::abs(v - sf.wsSample(p[i])));
    }
    EXPECT_GT(inside, 1000u);
    EXPECT_GT(worst, 0.0) << "16-bit bricks are not the float field";
    EXPECT_LT(worst, 1e-4); // values in [0, 1]: about 1/131068 per coefficient, plus float rounding
}

TEST(TestApi, BakeIntoAnotherTransformEqualsSampling)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const TSplineVolume m = fitGrid(*g, quickOptions());
    // Twice the resolution, shifted by a quarter voxel: every output voxel's value is the
    // model at its world point; every voxel of the box inside the active region near the
    // sphere is there.
    auto xf = openvdb::math::Transform::createLinearTransform(0.25);
    xf->postTranslate(Vec3d(0.0625, 0.0, -0.0625));
    const openvdb::CoordBBox box(openvdb::Coord(-40), openvdb::Coord(40));
    const openvdb::DoubleGrid::Ptr d = bake<openvdb::DoubleGrid>(m, "density", *xf, box, 0.0);
    ModelSampler<double> s(m, "density");
    size_t n = 0, inside = 0;
    for (auto v = d->cbeginValueOn(); v; ++v, ++n) {
        ASSERT_TRUE(box.isInside(v.getCoord()));
        ASSERT_EQ(*v, s.wsSample(xf->indexToWorld(v.getCoord())));
    }
    for (auto c = box.begin(); c; ++c) {
        const Vec3d ijk = m.worldToIndex(xf->indexToWorld(*c));
        if (m.isActiveAt(ijk)) {
            ++inside;
            ASSERT_TRUE(d->tree().isValueOn(*c)) << *c;
        }
    }
    EXPECT_EQ(n, inside);
    EXPECT_GT(n, 8 * g->activeVoxelCount() / 2);
    // With the default tolerance, voxels at the background stay inactive.
    const openvdb::FloatGrid::Ptr sparse = bake<openvdb::FloatGrid>(m, "density", *xf, box);
    EXPECT_LT(sparse->activeVoxelCount(), d->activeVoxelCount());
    EXPECT_THROW(bake<openvdb::Vec3SGrid>(m, "density", *xf, box), ValueError);
}

TEST(TestApi, CancelStopsAFitAndARender)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    FitOptions o = quickOptions();
    std::atomic<int> polls{0};
    o.cancel = [&] { return ++polls > 3; };
    EXPECT_THROW(fitGrid(*g, o), Cancelled);
    EXPECT_GT(polls.load(), 3);

    const TSplineVolume m = fitGrid(*g, quickOptions());
    RenderOptions ro;
    ro.camera.width = 64;
    ro.camera.height = 48;
    ro.frame = true;
    std::atomic<int> tiles{0};
    ro.settings.cancel = [&] { return ++tiles > 2; };
    EXPECT_THROW(renderImage(m, ro), Cancelled);
}

TEST(TestApi, FramedRenderShowsTheWholeVolume)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const TSplineVolume m = fitGrid(*g, quickOptions());
    RenderOptions ro;
    ro.camera.width = 80;
    ro.camera.height = 60;
    ro.frame = true;
    const render::Image img = renderImage(m, ro);
    ASSERT_EQ(img.width(), 80);
    ASSERT_EQ(img.height(), 60);
    auto alpha = [&](int x, int y) { return img.rgba[(size_t(y) * 80 + size_t(x)) * 4 + 3]; };
    EXPECT_GT(alpha(40, 30), 0.5f);
    // The border rows and columns see no medium: the sphere is inside the frame.
    for (int x = 0; x < 80; ++x) {
        EXPECT_EQ(alpha(x, 0), 0.0f);
        EXPECT_EQ(alpha(x, 59), 0.0f);
    }
    for (int y = 0; y < 60; ++y) {
        EXPECT_EQ(alpha(0, y), 0.0f);
        EXPECT_EQ(alpha(79, y), 0.0f);
    }
    // ... and fills a good part of it: its silhouette spans at least a third of the height.
    int rows = 0;
    for (int y = 0; y < 60; ++y) rows += alpha(40, y) > 0.0f;
    EXPECT_GT(rows, 20);
    // Without framing the camera stays at the world origin, inside the sphere's box.
    const render::CameraSettings cs = cameraFor(m, RenderOptions());
    EXPECT_EQ(cs.translate, Vec3d(0.0));
    EXPECT_TRUE(cs.lookat);
}

TEST(TestApi, InfoWithoutAFileDescribesTheModel)
{
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const TSplineVolume m = fitGrid(*g, quickOptions());
    const std::string j = io::modelInfoJson(m);
    EXPECT_NE(j.find("\"file\": null"), std::string::npos);
    EXPECT_NE(j.find("\"name\": \"density\""), std::string::npos);
    EXPECT_NE(j.find("\"coding\": \"quantised\""), std::string::npos);
    EXPECT_NE(j.find("\"tolerance_reached\": true"), std::string::npos);
}

TEST(TestApi, SurfaceShadingNormalsMatchTheClosedFormSphere)
{
    // The fog sphere's 0.5 isosurface is the sphere of radius 5 - 0.5 x 1.5 (the fog ramp is
    // -phi / 1.5 world units) about (1, -2, 0.5); its normals are radial. The rendered normal
    // must be the model's gradient direction at the hit (checked against ModelSampler), and
    // that is the sphere's normal up to the model's accuracy between samples. Lossless: the
    // quantisation noise of compact coding (steps of 2.7% of the range here) would tilt the
    // normals by a few degrees more.
    const openvdb::FloatGrid::Ptr g = fogSphere();
    FitOptions fo = quickOptions();
    fo.quantise = false;
    const TSplineVolume m = fitGrid(*g, fo);
    RenderOptions ro;
    ro.camera.width = 96;
    ro.camera.height = 96;
    ro.camera.perspective = false;
    ro.frame = true;
    ro.settings.shading = render::Shading::Surface;
    ro.settings.isovalue = 0.5;
    ro.settings.aovs = true;
    ro.settings.jitter = false;
    const render::Image img = renderImage(m, ro);
    ASSERT_EQ(img.normal.size(), size_t(3 * 96 * 96));
    const render::Camera cam(cameraFor(m, ro));
    const ModelSampler<double> s(m, "density");
    const Vec3d centre(1.0, -2.0, 0.5), light = ro.settings.lightDir.unitSafe();
    auto degrees = [](const Vec3d& a, const Vec3d& b) { return std::acos(std::min(1.0, a.dot(b))) * 180.0 / M_PI; };
    size_t hits = 0;
    double worstModel = 0.0, worstShade = 0.0, worstSphere = 0.0, sumSphere = 0.0, worstRadius = 0.0, sumRadius = 0.0;
    for (int y = 0; y < 96; ++y)
        for (int x = 0; x < 96; ++x) {
            const size_t o = size_t(y) * 96 + size_t(x);
            if (!std::isfinite(img.depth[o])) {
                EXPECT_EQ(img.rgba[4 * o + 3], 0.0f);
                continue;
            }
            ++hits;
            EXPECT_EQ(img.rgba[4 * o + 3], 1.0f);
            const render::WorldRay r = cam.ray(x, y);
            const Vec3d hit = r.eye + r.dir * double(img.depth[o]);
            const Vec3d n(img.normal[3 * o], img.normal[3 * o + 1], img.normal[3 * o + 2]);
            // The model's own normal: minus the gradient (the value falls outward), facing the camera.
            Vec3d nm = -Vec3d(s.wsGradient(hit)).unitSafe();
            if (nm.dot(r.dir) > 0.0) nm = -nm;
            worstModel = std::max(worstModel, degrees(n, nm));
            const double shade = 0.3 * std::abs(nm.dot(r.dir)) + 0.7 * std::max(0.0, nm.dot(light));
            worstShade = std::max(worstShade, std::abs(double(img.rgba[4 * o]) - shade));
            EXPECT_NEAR(s.wsSample(hit), 0.5, 1e-3);
            const Vec3d exact = (hit - centre).unitSafe();
            worstSphere = std::max(worstSphere, degrees(n, exact));
            sumSphere += degrees(n, exact);
            const double dr = (hit - centre).length() - 4.25;
            worstRadius = std::max(worstRadius, std::abs(dr));
            sumRadius += dr;
        }
    ASSERT_GT(hits, 500u);
    EXPECT_LT(worstModel, 0.05); // degrees: the renderer's normal is the model's
    EXPECT_LT(worstShade, 1e-4);
    EXPECT_LT(sumSphere / double(hits), 1.0); // degrees, mean
    EXPECT_LT(worstSphere, 5.0);
    EXPECT_LT(std::abs(sumRadius / double(hits)), 0.005); // world units (voxel 0.5): no bias
    EXPECT_LT(worstRadius, 0.08);
    std::printf("surface: %zu hits; normals: model %.4f deg, sphere mean %.3f / max %.3f deg; radius bias %.4f, max %.4f\n",
                hits, worstModel, sumSphere / double(hits), worstSphere, sumRadius / double(hits), worstRadius);
}

namespace {

/// A smooth field (values in [0.4, 0.8]) on the voxels of @a box for which @a keep holds,
/// in a "density" grid over a 0 background: the voxel-mask tests' volume.
openvdb::FloatGrid::Ptr smoothBox(const openvdb::CoordBBox& box,
                                  const std::function<bool(const openvdb::Coord&)>& keep = {})
{
    openvdb::initialize();
    auto g = openvdb::FloatGrid::create(0.0f);
    g->setName("density");
    auto acc = g->getAccessor();
    for (auto c = box.begin(); c; ++c)
        if (!keep || keep(*c))
            acc.setValue(*c, float(0.6 + 0.2 * std::sin(0.2 * (*c)[0] + 0.1 * (*c)[1]) * std::cos(0.15 * (*c)[2])));
    return g;
}

/// Fit @a g with a voxel mask, which must be kept: within the tolerance, on the active voxels.
TSplineVolume fitMasked(const openvdb::FloatGrid& g, const FitOptions& o)
{
    TSplineVolume m = fitGrid(g, o);
    EXPECT_TRUE(m.activeBlocks().hasVoxelMask());
    EXPECT_LE(m.attribute(0).fitStats().maxError, o.tolerance);
    EXPECT_EQ(m.attribute(0).fitStats().sampleCount, g.activeVoxelCount());
    return m;
}

} // namespace

TEST(TestApi, ACroppedVolumeKeepsItsVoxelMask)
{
    // A smooth volume cut by a box that is not leaf-aligned: every face of the box is a step
    // to the background inside partial leaves. The model keeps the active voxels as its voxel
    // mask, so it is the background at every inactive voxel (as the source is) and does not
    // refine along the faces: fewer control points than fitting those voxels as background
    // samples, the same tolerance at every voxel.
    const openvdb::CoordBBox box(openvdb::Coord(3, 2, 5), openvdb::Coord(26, 28, 21));
    const openvdb::FloatGrid::Ptr g = smoothBox(box);
    const FitOptions o = quickOptions();
    const TSplineVolume m = fitGrid(*g, o);
    const model::ActiveBlocks& ab = m.activeBlocks();
    ASSERT_TRUE(ab.hasVoxelMask());
    EXPECT_GT(ab.partialBlockCount(), 0u);
    EXPECT_EQ(ab.activeVoxelCount(), uint64_t(box.volume()));

    // Every voxel of every active leaf (the box's bounding leaves): the mask is the source's
    // topology, the model is the background outside it and within the tolerance inside it
    // (as a fraction of the range with the background included).
    const double range = 0.8; // [0, 0.8]: the background and the data's maximum
    ModelSampler<double> s(m, "density");
    double worst = 0.0;
    size_t inactive = 0;
    for (auto leaf = g->tree().cbeginLeaf(); leaf; ++leaf)
        for (openvdb::Index i = 0; i < 512; ++i) {
            const openvdb::Coord ijk = leaf->offsetToGlobalCoord(i);
            EXPECT_EQ(ab.isVoxelActive(ijk), leaf->isValueOn(i));
            const double v = s.isSample(ijk.asVec3d());
            if (leaf->isValueOn(i)) {
                worst = std::max(worst, std::abs(v - double(leaf->getValue(i))) / range);
            } else {
                ++inactive;
                EXPECT_EQ(v, 0.0);
                EXPECT_FALSE(s.isActive(ijk.asVec3d()));
            }
        }
    EXPECT_GT(inactive, 1000u);
    EXPECT_LE(worst, o.tolerance);
    EXPECT_NEAR(worst, m.attribute(0).fitStats().maxError, 1e-6);
    EXPECT_EQ(m.attribute(0).fitStats().sampleCount, uint64_t(box.volume()));

    // Fitting the inactive voxels as background samples takes many more control points.
    FitOptions off = o;
    off.voxelMask = FitOptions::VoxelMask::Off;
    const TSplineVolume full = fitGrid(*g, off);
    EXPECT_FALSE(full.activeBlocks().hasVoxelMask());
    EXPECT_LT(m.attribute(0).lattice().anchorCount() * 3, full.attribute(0).lattice().anchorCount() * 2);

    // A bake at the source's voxels activates exactly the source's voxels.
    const openvdb::FloatGrid::Ptr back =
        bake<openvdb::FloatGrid>(m, "density", g->transform(), openvdb::CoordBBox(openvdb::Coord(-8), openvdb::Coord(40)), 0.0);
    EXPECT_EQ(back->activeVoxelCount(), g->activeVoxelCount());
    EXPECT_TRUE(back->tree().hasSameTopology(g->tree()));

    // The mask survives the file (format version 3) and version 2 refuses it.
    const std::vector<uint8_t> bytes = io::serializeModel(m);
    const TSplineVolume r = io::deserializeModel(bytes.data(), bytes.size(), "mask.ts");
    EXPECT_TRUE(r.activeBlocks() == ab);
    ASSERT_TRUE(r.activeBlocks().hasVoxelMask());
    const openvdb::CoordBBox around = box.expandBy(2);
    for (auto it = around.begin(); it; ++it)
        EXPECT_EQ(r.activeBlocks().isVoxelActive(*it), ab.isVoxelActive(*it));
    io::WriteOptions v2;
    v2.version = 2;
    EXPECT_THROW(io::serializeModel(m, v2), ValueError);
    EXPECT_NO_THROW(io::serializeModel(full, v2));

    // A render with empty-space skipping (whose boxes shrink to the active voxels of partial
    // blocks, and whose samples test the mask) sees what the march of the whole domain sees:
    // the background outside the mask, whatever the spline does there.
    RenderOptions ro;
    ro.camera.width = 64;
    ro.camera.height = 48;
    ro.frame = true;
    ro.settings.jitter = false;
    ro.settings.threshold = 0.01;
    const render::Image skipped = renderImage(m, ro);
    ro.settings.skip = false;
    const render::Image marched = renderImage(m, ro);
    ro.settings.step = 0.02;
    const render::Image fine = renderImage(m, ro); // the reference: march in fine steps
    ASSERT_EQ(skipped.rgba.size(), fine.rgba.size());
    double dSkip = 0.0, dMarch = 0.0, alpha = 0.0;
    for (size_t i = 0; i < fine.rgba.size(); ++i) {
        dSkip += std::abs(skipped.rgba[i] - fine.rgba[i]);
        dMarch += std::abs(marched.rgba[i] - fine.rgba[i]);
    }
    for (size_t i = 3; i < fine.rgba.size(); i += 4) alpha += fine.rgba[i];
    EXPECT_GT(alpha, 0.1 * 64 * 48); // the box fills a good part of the frame
    // The faces where they are (the boxes' entry points), not where the first sample past them
    // falls: closer to the reference than the same step without skipping.
    EXPECT_LT(dSkip, 0.05 * alpha);
    EXPECT_LT(dSkip, 0.5 * dMarch);

    // Same model for one and two threads.
    FitOptions serial = o;
    serial.threaded = false;
    const TSplineVolume m1 = fitGrid(*g, serial);
    EXPECT_EQ(m1.attribute(0).controlValues(), m.attribute(0).controlValues());
}

TEST(TestApi, ACropOneVoxelPastALeafIsAStepToo)
{
    // The box [0, 16] x [0, 15] x [0, 15] ends one voxel into the leaves above x = 16 (a
    // volume of 2^k + 1 voxels, say): those leaves hold one full layer of samples, so every
    // pair of samples across their mask edge reaches into the neighbouring leaf. Judged by the
    // leaf alone they would not be steps: their masked voxels would be fitted at the
    // background (a jump of the whole range at the data's edge), the automatic choice would
    // keep no mask, and the fit would refine along the face (8.7k control points, 4.3k with
    // the mask forced on).
    const openvdb::FloatGrid::Ptr g = smoothBox(openvdb::CoordBBox(openvdb::Coord(0, 0, 0), openvdb::Coord(16, 15, 15)));
    const openvdb::MaskTree mask(g->tree(), false, openvdb::TopologyCopy());
    EXPECT_EQ(fit::maskEdgeStepShare(*g, mask), 1.0);
    const TSplineVolume m = fitMasked(*g, quickOptions());
    EXPECT_LT(m.attribute(0).lattice().anchorCount(), 2000u); // about 1.1k
}

TEST(TestApi, AMaskCutThroughASmoothFieldNeedsNoRefinement)
{
    // A slab z in [6, 8] cut out of a smooth field: the leaves below and above it extend
    // their own samples over it (the stand-ins), and the two extensions meet with a jump.
    // Stand-ins are weighted low against samples, so the spline need not follow that jump into
    // the samples; at full weight this fit took three rounds and 5.6k control points.
    const openvdb::FloatGrid::Ptr g = smoothBox(openvdb::CoordBBox(openvdb::Coord(0, 0, 0), openvdb::Coord(16, 15, 15)),
                                                [](const openvdb::Coord& c) { return c[2] < 6 || c[2] > 8; });
    const TSplineVolume m = fitMasked(*g, quickOptions());
    EXPECT_LT(m.attribute(0).lattice().anchorCount(), 2500u); // about 1.4k
}

TEST(TestApi, AFogVolumeNeedsNoVoxelMask)
{
    // Its rim falls to the background: the inactive voxels of its leaves are no step, so the
    // automatic choice keeps no voxel mask (it would cost bytes and save nothing).
    const openvdb::FloatGrid::Ptr g = fogSphere();
    const openvdb::MaskTree mask(g->tree(), false, openvdb::TopologyCopy());
    EXPECT_LT(fit::maskEdgeStepShare(*g, mask), 0.5);
    const TSplineVolume m = fitGrid(*g, quickOptions());
    EXPECT_FALSE(m.activeBlocks().hasVoxelMask());
}
