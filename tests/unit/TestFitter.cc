// SPDX-License-Identifier: Apache-2.0
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/fit/Fitter.h>
#include <tsvdb/fit/FitDetail.h>
#include <tsvdb/fit/Quantise.h>
#include <tsvdb/sample/ProceduralVolume.h>

#include <gtest/gtest.h>
#include <openvdb/tools/LevelSetSphere.h>
#include <openvdb/tools/LevelSetUtil.h>
#include <openvdb/tools/Count.h>

#include <cmath>
#include <functional>

using namespace tsvdb;
using namespace tsvdb::test;

namespace {

openvdb::FloatGrid::Ptr denseGrid(int n, const std::function<double(double, double, double)>& f)
{
    openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
    auto acc = g->getAccessor();
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j)
            for (int k = 0; k < n; ++k) acc.setValue(openvdb::Coord(i, j, k), float(f(i, j, k)));
    return g;
}

model::TSplineVolume domainOf(const fit::SampleSource& src, int rootSize)
{
    lattice::Coord origin, counts;
    model::domainFor(src.bbox(), rootSize, origin, counts);
    return model::TSplineVolume(origin, rootSize, counts);
}

int minCellSize(const lattice::TLattice& lat)
{
    int m = lat.rootSize();
    for (size_t c = 0; c < lat.cellCount(); ++c) m = std::min(m, lat.cellBox(c).extent()[0]);
    return m;
}

// Independent error over the samples as METHOD.md 5 defines them: every voxel of every leaf
// (inactive ones carry the background value) and every voxel of every active tile.
double independentMaxError(const model::Attribute& a, const openvdb::FloatGrid& g, double range)
{
    double mx = 0.0;
    auto check = [&](const openvdb::Coord& ijk, float value) {
        model::EvalResult r;
        a.field().eval(openvdb::Vec3d(ijk.asVec3d()), 0, r);
        mx = std::max(mx, std::abs(r.value[0] - double(value)) / range);
    };
    for (auto leaf = g.tree().cbeginLeaf(); leaf; ++leaf)
        for (auto it = leaf->cbeginValueAll(); it; ++it) check(it.getCoord(), *it);
    for (auto it = g.tree().cbeginValueOn(); it; ++it) {
        if (it.isVoxelValue()) continue;
        openvdb::CoordBBox bb;
        it.getBoundingBox(bb);
        for (auto c = bb.begin(); c; ++c) check(*c, *it);
    }
    return mx;
}

/// The fit statistics @a st of @a a (max, mean and RMS error) against an independent pass
/// over the active voxels of @a g.
void expectStatisticsOfTheModel(const model::FitStats& st, const model::Attribute& a, const openvdb::FloatGrid& g,
                                double range)
{
    double mx = 0, sum = 0, sq = 0;
    for (auto it = g.cbeginValueOn(); it; ++it) {
        model::EvalResult r;
        a.field().eval(openvdb::Vec3d(it.getCoord().asVec3d()), 0, r);
        const double d = r.value[0] - double(*it);
        mx = std::max(mx, std::abs(d));
        sum += std::abs(d);
        sq += d * d;
    }
    const double n = double(g.activeVoxelCount());
    EXPECT_NEAR(st.maxError, mx / range, 1e-6);
    EXPECT_NEAR(st.meanError, sum / n / range, 1e-9);
    EXPECT_NEAR(st.rmse, std::sqrt(sq / n), 1e-9);
}

/// A FitOptions::log that keeps in @a blocks the most row blocks of the symmetric product any
/// solve's log line reports.
std::function<void(const std::string&)> productBlocksLog(size_t& blocks)
{
    return [&blocks](const std::string& line) {
        const auto at = line.find(" product blocks");
        if (at == std::string::npos) return;
        const auto from = line.rfind(' ', at - 1) + 1;
        blocks = std::max<size_t>(blocks, std::stoul(line.substr(from, at - from)));
    };
}

} // namespace

TEST(TestFitter, ExactOnTheGeneratingLattice)
{
    // Data sampled from a known T-spline on a refined lattice is reproduced on that lattice:
    // a small lattice, and one large enough that the symmetric product runs in several row
    // blocks (counted from the solve's log line).
    struct Case { Coord roots; int splits; size_t minBlocks; };
    for (const Case& cs : {Case{Coord(2, 2, 2), 30, 1}, Case{Coord(6, 4, 4), 300, 4}}) {
        std::mt19937_64 rng(5);
        TLattice lat = randomLattice(rng, Coord(0), 8, cs.roots, cs.splits, 2);
        model::Attribute truth("f", model::AttributeType::Float, lat, {0.0}, model::Precision::Float64);
        std::vector<double> cv(truth.lattice().anchorCount());
        std::uniform_real_distribution<double> uni(0, 1);
        for (double& v : cv) v = uni(rng);
        truth.setControlValues(cv);
        openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
        {
            auto acc = g->getAccessor();
            for (int i = 0; i <= 8 * cs.roots[0]; ++i)
                for (int j = 0; j <= 8 * cs.roots[1]; ++j)
                    for (int k = 0; k <= 8 * cs.roots[2]; ++k) {
                        model::EvalResult r;
                        truth.field().eval(openvdb::Vec3d(i, j, k), 0, r);
                        acc.setValue(openvdb::Coord(i, j, k), float(r.value[0]));
                    }
        }
        auto src = fit::makeGridSource(g);
        fit::FitOptions opts;
        opts.solverTolerance = 1e-13;
        size_t blocks = 0;
        opts.log = productBlocksLog(blocks);
        const std::vector<double> x = fit::solveOnLattice(truth.lattice(), *src, 0.0, nullptr, opts);
        EXPECT_GE(blocks, cs.minBlocks) << truth.lattice().anchorCount() << " anchors";
        model::Attribute fitted("f", model::AttributeType::Float, lat, {0.0}, model::Precision::Float64);
        fitted.setControlValues(x);
        const double range = fit::sampleStats(*src).range();
        // float32 voxel data limits the achievable error to ~1e-7 of the range.
        EXPECT_LT(fit::measureError(fitted, *src, range).maxError, 1e-6) << truth.lattice().anchorCount() << " anchors";
        EXPECT_LT(independentMaxError(fitted, *g, range), 1e-6);
    }
}

TEST(TestFitter, SmoothFieldsNeedNoFineCells)
{
    const int n = 40;
    const std::function<double(double, double, double)> fields[2] = {
        [](double x, double y, double z) { return 0.2 + 0.01 * x + 0.0004 * y * y - 0.0002 * x * z; },
        [](double x, double y, double z) {
            return std::exp(-((x - 20) * (x - 20) + (y - 18) * (y - 18) + (z - 21) * (z - 21)) / (2 * 9.0 * 9.0)); // smooth at the 4-voxel scale
        }};
    for (const auto& f : fields) {
        auto g = denseGrid(n, f);
        auto src = fit::makeGridSource(g);
        fit::FitOptions opts;
        opts.tolerance = 0.001;
        opts.minCell = 4;
        opts.initialCell = 8;
        opts.smoothing = 1e-6;
        const model::Attribute a = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
        EXPECT_TRUE(a.fitStats().toleranceReached) << "max error " << a.fitStats().maxError;
        EXPECT_LE(a.fitStats().maxError, 0.001);
        EXPECT_GE(minCellSize(a.lattice()), 4);
    }
}

TEST(TestFitter, StatisticsAgreeWithIndependentRecomputation)
{
    auto g = denseGrid(24, [](double x, double y, double z) { return std::sin(0.3 * x) * std::cos(0.2 * y) + 0.01 * z; });
    auto src = fit::makeGridSource(g);
    fit::FitOptions opts;
    opts.maxIterations = 2;
    const model::Attribute a = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    const auto& st = a.fitStats();
    ASSERT_TRUE(st.valid);
    EXPECT_EQ(st.sampleCount, g->activeVoxelCount());
    const openvdb::math::MinMax<float> mm = openvdb::tools::minMax(g->tree());
    const float lo = mm.min(), hi = mm.max();
    EXPECT_EQ(st.valueMin, double(lo));
    EXPECT_EQ(st.valueMax, double(hi));
    const double range = double(hi) - lo;
    expectStatisticsOfTheModel(st, a, *g, range);
    EXPECT_EQ(st.controlPoints, a.lattice().anchorCount());
    EXPECT_EQ(st.iterations.back().controlPoints, a.lattice().anchorCount());
}

TEST(TestFitter, BitIdenticalForAnyThreadCount)
{
    auto g = denseGrid(24, [](double x, double y, double z) { return (x - 12) * (x - 12) + y * z > 90 ? 1.0 : 0.2; });
    auto src = fit::makeGridSource(g);
    fit::FitOptions opts;
    opts.maxIterations = 3;
    opts.threaded = true;
    // The symmetric product runs its row blocks in two parallel passes: make sure there are
    // several (the solve's log line counts them).
    size_t blocks = 0;
    opts.log = productBlocksLog(blocks);
    const model::Attribute a = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    EXPECT_GE(blocks, 4u);
    opts.log = nullptr;
    opts.threaded = false;
    const model::Attribute b = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    EXPECT_EQ(a.controlValues(), b.controlValues());
    EXPECT_EQ(a.lattice().structureBits(), b.lattice().structureBits());
}

TEST(TestFitter, SparseFogSphere)
{
    // The same volume as `vdb_tool -sphere d=32 r=1 -ls2fog`.
    openvdb::FloatGrid::Ptr g = openvdb::tools::createLevelSetSphere<openvdb::FloatGrid>(1.0f, openvdb::Vec3f(0), 1.0f / 16, 3.0f);
    openvdb::tools::sdfToFogVolume(*g);
    auto src = fit::makeGridSource(g);
    model::TSplineVolume m = domainOf(*src, 8);
    m.activeBlocks().setFromTopology(g->tree());
    fit::FitOptions opts;
    opts.tolerance = 0.02; // the C0 kinks of the fog ramp need 1-voxel cells for 1% (slow here)
    const model::Attribute a = fit::fitAttribute("density", *src, {0.0}, m, opts);
    m.addAttribute(a);
    const auto& st = m.attribute(0).fitStats();
    EXPECT_TRUE(st.toleranceReached) << st.maxError;
    EXPECT_NEAR(independentMaxError(m.attribute(0), *g, st.valueMax - st.valueMin), st.maxError, 1e-6);
    // Outside the active blocks the model is the background.
    model::EvalResult r;
    EXPECT_FALSE(m.evalIndex(0, openvdb::Vec3d(-33, -33, -33), 0, r));
    int outside = 0;
    const auto dom = m.domain();
    std::mt19937_64 rng(3);
    for (int i = 0; i < 2000; ++i) {
        const auto p = randomPoint(rng, dom);
        if (m.activeBlocks().isActiveAt(p)) continue;
        ++outside;
        m.evalIndex(0, p, 0, r);
        EXPECT_EQ(r.value[0], 0.0);
    }
    EXPECT_GT(outside, 100);
}

TEST(TestFitter, QuantisedFitsStayWithinTheTolerance)
{
    // Sharp and smooth parts: the fit aims for its share of the tolerance, the quantiser takes
    // the rest, and the stored model (its values on the step's grid) is within the tolerance at
    // every sample, by an independent pass; the statistics are the quantised model's.
    auto g = denseGrid(24, [](double x, double y, double z) {
        return ((x - 12) * (x - 12) + (y - 11) * (y - 11) + (z - 12) * (z - 12) < 40 ? 0.8 : 0.1) +
               0.1 * std::sin(0.3 * x + 0.2 * z);
    });
    auto src = fit::makeGridSource(g);
    const openvdb::math::MinMax<float> mm = openvdb::tools::minMax(g->tree());
    const double range = std::max(double(mm.max()), 0.0) - std::min(double(mm.min()), 0.0); // the background's included
    fit::FitOptions opts;
    opts.tolerance = 0.02;
    opts.quantise = true;
    std::string quantLine;
    opts.log = [&](const std::string& l) {
        if (l.rfind("quantised", 0) == 0) quantLine = l;
    };
    const model::Attribute a = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    const auto& st = a.fitStats();
    EXPECT_FALSE(quantLine.empty());
    ASSERT_GT(a.quantisationStep(), 0.0);
    // at least the guaranteed step: twice what the fit left of the tolerance
    const double fitMax = st.iterations.back().maxError;
    EXPECT_LE(fitMax, opts.fitShare * opts.tolerance + 1e-12);
    EXPECT_GE(a.quantisationStep(), 2.0 * (opts.tolerance - std::min(fitMax, opts.tolerance)) * range * (1 - 1e-12));
    EXPECT_NO_THROW(a.quantisedValues());
    EXPECT_TRUE(st.toleranceReached);
    EXPECT_EQ(st.tolerance, 0.02);
    const double independent = independentMaxError(a, *g, range);
    EXPECT_LE(independent, opts.tolerance);
    EXPECT_NEAR(independent, st.maxError, 1e-6);
    expectStatisticsOfTheModel(st, a, *g, range);
    // the same model for any thread count
    opts.threaded = false;
    opts.log = nullptr;
    const model::Attribute b = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    EXPECT_EQ(a.controlValues(), b.controlValues());
    EXPECT_EQ(a.quantisationStep(), b.quantisationStep());
}

TEST(TestFitter, PrunedQuantisationTrialsAgreeWithFullMeasurements)
{
    // The step search evaluates only the cells that could pass the tolerance and stops at the
    // first sample above it; the same bisection over full measurements of every sample must
    // choose the same step, and errorWithin must agree with measureError on either side of the
    // measured maximum.
    auto g = denseGrid(20, [](double x, double y, double z) {
        return ((x - 10) * (x - 10) + (y - 9) * (y - 9) + (z - 10) * (z - 10) < 30 ? 0.7 : 0.05) +
               0.1 * std::cos(0.4 * y + 0.3 * x);
    });
    auto src = fit::makeGridSource(g);
    const openvdb::math::MinMax<float> mm = openvdb::tools::minMax(g->tree());
    const double range = double(mm.max()) - mm.min();
    fit::FitOptions opts;
    opts.tolerance = 0.016; // the fit aims for 0.8 of the tolerance
    model::Attribute a = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    const fit::ErrorStats fitErr = fit::measureError(a, *src, range);
    ASSERT_LE(fitErr.maxError, opts.tolerance);
    std::vector<uint32_t> all(a.lattice().cellCount());
    for (size_t c = 0; c < all.size(); ++c) all[c] = uint32_t(c);
    EXPECT_TRUE(fit::errorWithin(a, *src, range, fitErr.maxError * (1 + 1e-6), all));
    EXPECT_FALSE(fit::errorWithin(a, *src, range, fitErr.maxError * (1 - 1e-6), all));
    size_t visited = 0;
    EXPECT_FALSE(fit::errorWithin(a, *src, range, fitErr.maxError * (1 - 1e-6), all, false, &visited));
    // serially, the visit stops at the worst cell: the cells listed by decreasing error
    std::vector<uint32_t> worstFirst = all;
    std::stable_sort(worstFirst.begin(), worstFirst.end(),
                     [&](uint32_t x, uint32_t y) { return fitErr.cellMaxError[x] > fitErr.cellMaxError[y]; });
    EXPECT_FALSE(fit::errorWithin(a, *src, range, fitErr.maxError * (1 - 1e-6), worstFirst, false, &visited));
    EXPECT_EQ(visited, 1u);
    EXPECT_TRUE(fit::errorWithin(a, *src, range, fitErr.maxError * (1 + 1e-6), worstFirst, false, &visited));
    EXPECT_EQ(visited, all.size());

    const double tol = 0.02;
    const std::vector<double> exact = a.controlValues();
    const double q0 = 2.0 * (tol - fitErr.maxError) * range;
    auto fullPasses = [&](int j) {
        model::Attribute t = a;
        t.setControlValues(exact);
        t.quantise(q0 * std::pow(2.0, double(j) / fit::kQuantisationStepsPerOctave));
        return fit::measureError(t, *src, range).maxError <= tol;
    };
    int lo = 0, hi = fit::kQuantisationSteps + 1;
    while (hi - lo > 1) {
        const int mid = (lo + hi) / 2;
        (fullPasses(mid) ? lo : hi) = mid;
    }
    const fit::QuantisationResult qr = fit::quantiseWithinTolerance(a, *src, range, tol, fitErr);
    EXPECT_NEAR(qr.step, q0 * std::pow(2.0, double(lo) / fit::kQuantisationStepsPerOctave), 1e-12 * range);
    EXPECT_GT(lo, 0); // neighbouring quantisation errors cancel: more than the guaranteed step
    EXPECT_LE(qr.err.maxError, tol);
    EXPECT_NEAR(qr.err.maxError, independentMaxError(a, *g, range), 1e-6);
    EXPECT_LE(qr.candidateCells, uint64_t(qr.trials) * all.size());

    // A tolerance far above the fit's error makes every cell a candidate: the trials are then
    // measurements, and the last passing one at the chosen step is the statistics returned,
    // bit for bit those of a measurement of the quantised model.
    model::Attribute wide = a;
    wide.setControlValues(exact);
    const fit::QuantisationResult qw = fit::quantiseWithinTolerance(wide, *src, range, 0.2, fitErr);
    EXPECT_FALSE(qw.finalMeasurement);
    EXPECT_EQ(qw.candidateCells, uint64_t(qw.trials) * all.size());
    const fit::ErrorStats m = fit::measureError(wide, *src, range);
    EXPECT_LE(m.maxError, 0.2);
    EXPECT_EQ(qw.err.maxError, m.maxError);
    EXPECT_EQ(qw.err.meanError, m.meanError);
    EXPECT_EQ(qw.err.rmse, m.rmse);
    EXPECT_EQ(qw.err.samples, m.samples);
    EXPECT_EQ(qw.err.cellMaxError, m.cellMaxError);
    EXPECT_EQ(qw.err.cellSum, m.cellSum);
    // measureErrorWithin: the full measurement within the tolerance, nothing above it
    const auto within = fit::measureErrorWithin(wide, *src, range, m.maxError);
    ASSERT_TRUE(within.has_value());
    EXPECT_EQ(within->cellMaxError, m.cellMaxError);
    EXPECT_FALSE(fit::measureErrorWithin(wide, *src, range, m.maxError * (1 - 1e-6)).has_value());
}

TEST(TestFitter, ASolveOverTheMemoryLimitIsRefusedBeforeItsAllocations)
{
    auto g = denseGrid(16, [](double x, double y, double z) { return 0.01 * (x * y + z); });
    auto src = fit::makeGridSource(g);
    fit::FitOptions opts;
    opts.maxMemoryBytes = uint64_t(1) << 20; // less than the process holds already
    try {
        fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
        FAIL() << "no ResourceError";
    } catch (const ResourceError& e) {
        const std::string m = e.what();
        EXPECT_NE(m.find("non-zeros"), std::string::npos) << m;
        EXPECT_NE(m.find("memory limit of 1 MB"), std::string::npos) << m;
    }
    opts.maxMemoryBytes = uint64_t(1) << 40; // ample
    EXPECT_NO_THROW(fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts));
}

TEST(TestFitter, WideningSplitsTheCoarserNeighboursOfTheFinestCells)
{
    // 16^3 of 2-voxel cells with a few split to 1 voxel: afterwards every cell touching one of
    // those is a 1-voxel cell, and no other cell was split.
    using lattice::Coord;
    using lattice::IntBox;
    lattice::TLattice lat(Coord(0), 8, Coord(2, 2, 2));
    lat.refineUniform(2);
    lat.build(false);
    std::vector<IntBox> finest;
    for (const Coord& p : {Coord(6, 6, 6), Coord(8, 6, 6), Coord(2, 12, 4)}) {
        const int32_t c = lat.cellAt(p.asVec3d() + openvdb::Vec3d(0.5));
        ASSERT_GE(c, 0);
        lat.split(lat.cellNode(size_t(c)));
    }
    lat.build(false);
    size_t twos = 0, expected = 0;
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        const IntBox cb = lat.cellBox(c);
        if (cb.extent()[0] == 1) {
            finest.push_back(cb);
            continue;
        }
        ++twos;
        bool touches = false;
        for (int32_t o : lat.cellsOverlapping(IntBox{cb.lo - Coord(1), cb.hi + Coord(1)}))
            touches = touches || lat.cellBox(size_t(o)).extent()[0] == 1;
        expected += touches;
    }
    auto g = denseGrid(16, [](double, double, double) { return 0.5; });
    auto src = fit::makeGridSource(g);
    const size_t n = fit::widenFinestBands(lat, *src, {0.0}, 0.0, 1);
    EXPECT_EQ(n, expected);
    EXPECT_GT(n, 0u);
    lat.build(false);
    size_t twosAfter = 0;
    for (size_t c = 0; c < lat.cellCount(); ++c) twosAfter += lat.cellBox(c).extent()[0] == 2;
    EXPECT_EQ(twosAfter, twos - n);
    for (const IntBox& f : finest)
        for (int32_t o : lat.cellsOverlapping(IntBox{f.lo - Coord(1), f.hi + Coord(1)}))
            EXPECT_EQ(lat.cellBox(size_t(o)).extent()[0], 1);
    // With a tolerance the data meet (a constant), the local test splits nothing.
    lattice::TLattice again(Coord(0), 8, Coord(2, 2, 2));
    again.refineUniform(2);
    again.build(false);
    again.split(again.cellNode(size_t(again.cellAt(openvdb::Vec3d(6.5)))));
    again.build(false);
    EXPECT_EQ(fit::widenFinestBands(again, *src, {0.0}, 1e-3, 1), 0u);
}

TEST(TestFitter, RejectsNonFiniteAndEmpty)
{
    auto g = denseGrid(8, [](double x, double, double) { return x; });
    g->tree().setValue(openvdb::Coord(3, 4, 5), std::numeric_limits<float>::quiet_NaN());
    auto src = fit::makeGridSource(g);
    try {
        fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), fit::FitOptions());
        FAIL();
    } catch (const ValueError& e) {
        EXPECT_NE(std::string(e.what()).find("1 NaN/Inf voxels (first at [3,4,5])"), std::string::npos) << e.what();
    }
}

TEST(TestFitter, SharpInterfacesRefineLocally)
{
    // Colour + opacity with sharp material interfaces (block, sphere, slab), like the
    // thesis's Cube/Particle models.
    sample::ProceduralVolume pv;
    pv.size = 64;
    const openvdb::GridPtrVec grids = pv.makeGrids();
    for (const auto& g : grids) {
        auto src = fit::makeGridSource(g);
        const model::TSplineVolume m = domainOf(*src, 8);
        fit::FitOptions opts; // defaults: 1% tolerance, 8-voxel initial cells
        const model::Attribute a =
            fit::fitAttribute(g->getName(), *src, std::vector<double>(size_t(src->channels()), 0.0), m, opts);
        const auto& st = a.fitStats();
        EXPECT_TRUE(st.toleranceReached) << g->getName() << ": " << st.maxError;
        EXPECT_LE(st.iterations.size(), 5u) << g->getName();
        // Inserted control points: anchors the initial lattice did not have.
        lattice::TLattice init = m.makeLattice();
        init.refineUniform(opts.initialCell);
        init.build();
        size_t inserted = 0, within2 = 0, within3 = 0, within4 = 0;
        for (const auto& an : a.lattice().anchors()) {
            if (init.findAnchor(an.position, an.phantom) >= 0) continue;
            ++inserted;
            const double d = pv.interfaceDistance(an.position.asVec3d());
            within2 += d <= 2.0;
            within3 += d <= 3.0;
            within4 += d <= 4.0;
        }
        std::printf("%s: %zu inserted, %.3f within 2 voxels, %.3f within 3, %.3f within 4; %.3f control points per sample\n",
                    g->getName().c_str(), inserted, double(within2) / double(inserted), double(within3) / double(inserted),
                    double(within4) / double(inserted), double(a.lattice().anchorCount()) / double(st.sampleCount));
        ASSERT_GT(inserted, 0u);
        // Measured: 66% (opacity) and 65% (colour) within 2 voxels, 82% and 81% within 3, 90% and
        // 89% within 4 (the bands of 1-voxel cells are widened by one 2-voxel cell either side;
        // without that, 73% within 2 and 90% within 3).
        EXPECT_GE(double(within2) / double(inserted), 0.60) << g->getName();
        EXPECT_GE(double(within3) / double(inserted), 0.77) << g->getName();
        EXPECT_GE(double(within4) / double(inserted), 0.85) << g->getName();
        // This volume is interface-dense (about 1.1 control points per sample); guard against
        // refinement spreading beyond that.
        EXPECT_LE(double(a.lattice().anchorCount()), 1.2 * double(st.sampleCount)) << g->getName();
        // The model is the background where the object is not (outside its block).
        model::EvalResult r;
        a.field().eval(openvdb::Vec3d(1, 1, 1), 0, r);
        EXPECT_NEAR(r.value[0], 0.0, 0.01);
    }
}

TEST(TestFitter, MixedPrecisionAndMultiChannelSolvesAgree)
{
    // Three channels (smooth, sharp, noisy) solved together, with the float matrix and with
    // the double one, against each channel solved alone in double: the multi-column CG and
    // preconditioner must give every column its own solve, and float rounding of the matrix
    // must stay far below the requested accuracy.
    const int n = 24;
    auto f = [](int c, double x, double y, double z) {
        if (c == 0) return 0.3 + 0.02 * x - 0.01 * y + 0.0005 * x * z;
        if (c == 1) return (x - 12) * (x - 12) + (y - 11) * (y - 11) + (z - 12) * (z - 12) < 50 ? 0.9 : 0.1;
        return 0.5 + 0.3 * std::sin(0.7 * x + 0.3 * y) * std::cos(0.5 * z);
    };
    openvdb::Vec3SGrid::Ptr g = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
    std::array<openvdb::FloatGrid::Ptr, 3> single;
    for (int c = 0; c < 3; ++c) single[size_t(c)] = denseGrid(n, [&](double x, double y, double z) { return f(c, x, y, z); });
    {
        auto acc = g->getAccessor();
        for (int i = 0; i < n; ++i)
            for (int j = 0; j < n; ++j)
                for (int k = 0; k < n; ++k)
                    acc.setValue(openvdb::Coord(i, j, k), openvdb::Vec3s(float(f(0, i, j, k)), float(f(1, i, j, k)), float(f(2, i, j, k))));
    }
    std::mt19937_64 rng(11);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(3, 3, 3), 60, 2);
    lat.build();
    auto src = fit::makeGridSource(g);
    fit::FitOptions opts;
    opts.solverTolerance = 1e-3; // step 1e-5 of the range: the float matrix still applies
    std::string lastLog;
    opts.log = [&](const std::string& s) { lastLog = s; };
    const std::vector<double> mixed = fit::solveOnLattice(lat, *src, 1e-5, nullptr, opts, nullptr, 1.0);
    EXPECT_NE(lastLog.find("float matrix"), std::string::npos) << lastLog;
    opts.mixedPrecision = false;
    const std::vector<double> full = fit::solveOnLattice(lat, *src, 1e-5, nullptr, opts, nullptr, 1.0);
    EXPECT_NE(lastLog.find("double matrix"), std::string::npos) << lastLog;
    ASSERT_EQ(mixed.size(), lat.anchorCount() * 3);
    ASSERT_EQ(full.size(), mixed.size());
    // Compare the models where the data is: control values of weakly determined anchors may
    // differ more without changing the fit.
    model::Attribute am("c", model::AttributeType::Vec3, lat, {0.0, 0.0, 0.0}, mixed, model::Precision::Float64);
    model::Attribute af("c", model::AttributeType::Vec3, lat, {0.0, 0.0, 0.0}, full, model::Precision::Float64);
    double worstMixed = 0.0, worstSingle = 0.0;
    for (int c = 0; c < 3; ++c) {
        auto s1 = fit::makeGridSource(single[size_t(c)]);
        const std::vector<double> one = fit::solveOnLattice(lat, *s1, 1e-5, nullptr, opts, nullptr, 1.0);
        model::Attribute a1("s", model::AttributeType::Float, lat, {0.0}, one, model::Precision::Float64);
        for (int i = 0; i < n; ++i)
            for (int j = 0; j < n; ++j)
                for (int k = 0; k < n; ++k) {
                    model::EvalResult rm, rf, r1;
                    const openvdb::Vec3d p(i, j, k);
                    am.field().eval(p, 0, rm);
                    af.field().eval(p, 0, rf);
                    a1.field().eval(p, 0, r1);
                    worstMixed = std::max(worstMixed, std::abs(rm.value[c] - rf.value[c]));
                    worstSingle = std::max(worstSingle, std::abs(r1.value[0] - rf.value[c]));
                }
    }
    // All solves stop within a control-value step of 1e-5 of the range.
    EXPECT_LT(worstMixed, 1e-5);
    EXPECT_LT(worstSingle, 1e-5);
    // A tight solve never uses the float matrix.
    opts.mixedPrecision = true;
    opts.solverTolerance = 1e-6;
    fit::solveOnLattice(lat, *src, 1e-5, nullptr, opts, nullptr, 1.0);
    EXPECT_NE(lastLog.find("double matrix"), std::string::npos) << lastLog;
}

TEST(TestFitter, BlockSolvesAgreeWithTheGlobalSolve)
{
    // A sharp sphere on a smooth ramp. A fit whose solves sweep over three spatial blocks (one
    // ring of overlap) against the same fit solving globally: both reach the tolerance with
    // nearly the same errors and lattices, and the blocks are the same for any thread count.
    const int n = 32;
    auto g = denseGrid(n, [](double x, double y, double z) {
        return 0.01 * x + ((x - 15) * (x - 15) + (y - 17) * (y - 17) + (z - 14) * (z - 14) < 80 ? 0.8 : 0.1);
    });
    auto src = fit::makeGridSource(g);
    fit::FitOptions fo;
    fo.tolerance = 0.01;
    fo.maxIterations = 4;
    fo.solveBlockSize = 0;
    // Refinement rounds after the first solve (which band widening would mostly make
    // unnecessary here) are part of what the block solves must reproduce.
    fo.widenFinestBands = false;
    const model::TSplineVolume dom = domainOf(*src, 8);
    const model::Attribute global = fit::fitAttribute("f", *src, {0.0}, dom, fo);
    size_t sweeps = 0;
    fo.log = [&](const std::string& s) { sweeps += s.find("solved in 3 blocks") != std::string::npos; };
    fo.solveBlockSize = global.fitStats().iterations.front().controlPoints / 3 + 1;
    const model::Attribute blocked = fit::fitAttribute("f", *src, {0.0}, dom, fo);
    EXPECT_GE(sweeps, 1u);
    const auto &gs = global.fitStats(), &bs = blocked.fitStats();
    EXPECT_TRUE(gs.toleranceReached) << gs.maxError;
    EXPECT_TRUE(bs.toleranceReached) << bs.maxError;
    EXPECT_NEAR(bs.maxError, gs.maxError, 0.1 * fo.tolerance);
    EXPECT_NEAR(bs.meanError, gs.meanError, 0.1 * gs.meanError);
    EXPECT_NEAR(double(bs.controlPoints), double(gs.controlPoints), 0.05 * double(gs.controlPoints));
    std::printf("global: %zu control points, max %.4f%% mean %.5f%%; blocks: %zu, max %.4f%% mean %.5f%%\n",
                size_t(gs.controlPoints), 100 * gs.maxError, 100 * gs.meanError, size_t(bs.controlPoints),
                100 * bs.maxError, 100 * bs.meanError);
    fo.log = nullptr;
    fo.threaded = false;
    const model::Attribute serial = fit::fitAttribute("f", *src, {0.0}, dom, fo);
    EXPECT_EQ(serial.controlValues(), blocked.controlValues());
}

TEST(TestFitter, BlockBoundaryGrowsTheSameRing)
{
    // The ring of overlap around a solve block, grown from the block's anchors that share a
    // root's list with an outside unknown (blockBoundary), against the ring grown from every
    // anchor of the block, and against a brute-force ring (all pairs with overlapping
    // supports), on random T-lattices and blocks of several shapes.
    std::mt19937_64 rng(23);
    size_t edgeTotal = 0, blockTotal = 0;
    for (int trial = 0; trial < 6; ++trial) {
        TLattice lat = randomLattice(rng, Coord(0), 8, Coord(6, 3, 2), 60, 2);
        lat.build();
        const size_t na = lat.anchorCount();
        std::vector<uint8_t> unknown(na), inBlock(na, 0);
        std::vector<uint32_t> block;
        const int32_t cut = 16 + int32_t(rng() % 16);
        for (size_t a = 0; a < na; ++a) {
            unknown[a] = rng() % 8 != 0; // some anchors held
            const Coord p = lat.anchors()[a].position;
            const bool in = trial % 2 ? p[0] < cut : p[0] + p[2] < cut + 8; // a slab, a wedge
            if (in && unknown[a]) {
                block.push_back(uint32_t(a));
                inBlock[a] = 1;
            }
        }
        ASSERT_FALSE(block.empty());
        auto outside = [&](uint32_t b) { return unknown[b] && !inBlock[b]; };
        const std::vector<uint32_t> edge = fit::detail::blockBoundary(lat, block, outside, true);
        edgeTotal += edge.size(); // roots away from the cut hold block anchors only (unless
        blockTotal += block.size(); // coarse anchors' supports reach them)
        auto ring = [&](const std::vector<uint32_t>& from) {
            std::vector<uint8_t> taken(na, 0);
            std::vector<uint32_t> out;
            fit::detail::growRings(
                lat, from, 1, true, outside,
                [&](uint32_t b) {
                    if (taken[b]) return false;
                    taken[b] = 1;
                    out.push_back(b);
                    return true;
                },
                [] { return false; });
            std::sort(out.begin(), out.end());
            return out;
        };
        const std::vector<uint32_t> fromEdge = ring(edge), fromAll = ring(block);
        std::vector<uint32_t> brute;
        for (size_t b = 0; b < na; ++b) {
            if (!outside(uint32_t(b))) continue;
            const lattice::IntBox sb = lat.support(b);
            bool coupled = false;
            for (uint32_t a : block) {
                const lattice::IntBox sa = lat.support(a);
                bool meet = true;
                for (int ax = 0; ax < 3; ++ax)
                    meet = meet && std::max(sa.lo[ax], sb.lo[ax]) < std::min(sa.hi[ax], sb.hi[ax]);
                if ((coupled = meet)) break;
            }
            if (coupled) brute.push_back(uint32_t(b));
        }
        EXPECT_FALSE(brute.empty());
        EXPECT_EQ(fromAll, brute);
        EXPECT_EQ(fromEdge, brute);
    }
    EXPECT_LT(edgeTotal, blockTotal * 3 / 4);
}

TEST(TestFitter, LocalRoundsKeepTheErrorsOfUnchangedCells)
{
    // Smooth, with one small sharp-edged inclusion: after the first round only anchors near
    // it change, and the measurement evaluates only the cells their functions reach.
    auto g = denseGrid(40, [](double x, double y, double z) {
        const bool in = std::abs(x - 25.3) < 2.6 && std::abs(y - 14.6) < 3.1 && std::abs(z - 20.2) < 2.2;
        return 0.3 + 0.2 * std::sin(0.15 * x + 0.1 * y) * std::cos(0.12 * z) + (in ? 0.5 : 0.0);
    });
    auto src = fit::makeGridSource(g);
    fit::FitOptions opts;
    opts.tolerance = 0.0036; // of the range [0, 1], the background included
    std::vector<std::pair<size_t, size_t>> evaluated; // per round: cells evaluated, cells
    opts.log = [&evaluated](const std::string& line) {
        size_t e = 0, n = 0;
        const auto at = line.find("error measurement");
        if (at != std::string::npos && std::sscanf(line.c_str() + line.find('(', at), "(%zu of %zu", &e, &n) == 2)
            evaluated.emplace_back(e, n);
    };
    const model::Attribute a = fit::fitAttribute("f", *src, {0.0}, domainOf(*src, 8), opts);
    const auto& st = a.fitStats();
    ASSERT_GE(evaluated.size(), 2u);
    EXPECT_EQ(evaluated.front().first, evaluated.front().second);
    EXPECT_LT(evaluated.back().first, evaluated.back().second / 2); // the last round kept most
    // The reported statistics (of the best model; later rounds took most cells' from earlier
    // ones) against an independent recomputation.
    ASSERT_EQ(st.iterations.size(), evaluated.size());
    const double range = st.valueMax - st.valueMin;
    expectStatisticsOfTheModel(st, a, *g, range);
    EXPECT_EQ(st.controlPoints, a.lattice().anchorCount());
}

TEST(TestFitter, BlockErrorsFromTheMeasurementMatchAPassOverTheSamples)
{
    // 25^3 voxels: the domain's upper faces hold samples (cells there reach into the next
    // block), and 16-voxel initial cells span several blocks; the other cells lie in one.
    auto g = denseGrid(25, [](double x, double y, double z) {
        return 0.4 + 0.3 * std::sin(0.2 * x) * std::cos(0.15 * y + 0.1 * z) + ((x - 12) * (x - 12) + y * z > 150 ? 0.3 : 0.0);
    });
    auto src = fit::makeGridSource(g);
    model::TSplineVolume m = domainOf(*src, 16);
    m.activeBlocks().setFromTopology(g->tree());
    for (int initial : {8, 16}) {
        fit::FitOptions opts;
        opts.initialCell = initial;
        opts.maxIterations = 3;
        const model::Attribute a = fit::fitAttribute("f", *src, {0.0}, m, opts);
        const auto& st = a.fitStats();
        const std::vector<float> ref = fit::blockErrors(a, *src, st.valueMax - st.valueMin, m.activeBlocks());
        ASSERT_EQ(a.blockErrors().size(), ref.size());
        ASSERT_EQ(ref.size(), m.activeBlocks().count());
        double total = 0;
        for (size_t i = 0; i < ref.size(); ++i) {
            EXPECT_NEAR(a.blockErrors()[i], ref[i], 1e-6 * ref[i] + 1e-12) << "block " << i << ", initial cell " << initial;
            total += ref[i];
        }
        EXPECT_GT(total, 0.0);
    }
}

TEST(TestFitter, AnchorsWithoutSamplesAreHeldAtTheBackground)
{
    // Data in two separated leaves of a 32^3 domain: anchorsNearSamples against a brute-force
    // scan of every anchor's closed support, and the held anchors keep the background while
    // the samples are fitted as closely as without holding them.
    openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.25f);
    {
        auto acc = g->getAccessor();
        for (int i = 0; i < 8; ++i)
            for (int j = 0; j < 8; ++j)
                for (int k = 0; k < 8; ++k) {
                    acc.setValue(openvdb::Coord(i, j, k), float(0.5 + 0.05 * i - 0.02 * j * k / 8.0));
                    acc.setValue(openvdb::Coord(24 + i, 24 + j, 16 + k), float(0.9 - 0.03 * (i + j)));
                }
    }
    auto src = fit::makeGridSource(g);
    std::mt19937_64 rng(7);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(4, 4, 4), 20, 2);
    lat.build();
    const std::vector<uint32_t> near = fit::detail::anchorsNearSamples(lat, *src, true);
    auto cur = src->cursor();
    std::vector<uint32_t> brute;
    for (size_t a = 0; a < lat.anchorCount(); ++a) {
        const lattice::IntBox& sb = lat.support(a);
        bool found = false;
        double v;
        for (int z = sb.lo[2]; z <= sb.hi[2] && !found; ++z)
            for (int y = sb.lo[1]; y <= sb.hi[1] && !found; ++y)
                for (int x = sb.lo[0]; x <= sb.hi[0] && !found; ++x) found = cur->at(Coord(x, y, z), &v);
        if (found) brute.push_back(uint32_t(a));
    }
    EXPECT_EQ(near, brute);
    ASSERT_LT(near.size(), lat.anchorCount() / 2);

    auto domain = domainOf(*src, 8);
    fit::FitOptions opts;
    opts.tolerance = 0.005;
    const model::Attribute held = fit::fitAttribute("f", *src, {0.25}, domain, opts);
    opts.holdUnsampledAnchors = false;
    const model::Attribute solved = fit::fitAttribute("f", *src, {0.25}, domain, opts);
    EXPECT_LE(held.fitStats().maxError, opts.tolerance);
    EXPECT_LE(held.fitStats().maxError, solved.fitStats().maxError + 1e-4);
    // Where no solved anchor's function reaches, the held model is the background.
    const lattice::TLattice& fl = held.lattice();
    const std::vector<uint32_t> solvedFor = fit::detail::anchorsNearSamples(fl, *src, true);
    const lattice::IntBox dom = fl.domain();
    int checked = 0;
    for (int z = dom.lo[2]; z <= dom.hi[2]; ++z)
        for (int y = dom.lo[1]; y <= dom.hi[1]; ++y)
            for (int x = dom.lo[0]; x <= dom.hi[0]; ++x) {
                bool reached = false;
                for (uint32_t a : solvedFor) {
                    const lattice::IntBox& sb = fl.support(a);
                    reached = reached || (sb.lo[0] < x + 1 && x - 1 < sb.hi[0] && sb.lo[1] < y + 1 && y - 1 < sb.hi[1] &&
                                          sb.lo[2] < z + 1 && z - 1 < sb.hi[2]);
                }
                if (reached) continue;
                model::EvalResult r;
                held.field().eval(openvdb::Vec3d(x, y, z), 0, r);
                EXPECT_NEAR(r.value[0], 0.25, 1e-6) << x << "," << y << "," << z;
                ++checked;
            }
    EXPECT_GT(checked, 100);
}
