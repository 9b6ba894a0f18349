// SPDX-License-Identifier: Apache-2.0
// BrickField (the renderer's evaluation form) against the brute-force T-spline sum over every
// anchor (Cox-de Boor, independent of both Bezier extraction and knot insertion), finite
// differences and closed forms.
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/model/BrickField.h>
#include <tsvdb/model/TSplineVolume.h>

#include <gtest/gtest.h>
#include <tbb/parallel_for.h>

#include <cstring>
#include <unistd.h>

using namespace tsvdb;
using namespace tsvdb::test;
using model::BrickField;
using model::EvalResult;

namespace {

std::vector<double> randomControl(std::mt19937_64& rng, size_t n)
{
    std::uniform_real_distribution<double> u(-1.0, 2.0);
    std::vector<double> c(n);
    for (double& v : c) v = u(rng);
    return c;
}

/// Points inside @a box, with its corners and some points on faces and on integer planes
/// (knots, cell faces, block faces), where the tie rules matter.
std::vector<Vec3d> testPoints(std::mt19937_64& rng, const lattice::IntBox& box, int n)
{
    std::vector<Vec3d> pts;
    for (int i = 0; i < n; ++i) {
        Vec3d p = randomPoint(rng, box);
        if (i % 4 == 1) p[i % 3] = std::floor(p[i % 3]);
        if (i % 16 == 3) p[(i + 1) % 3] = box.lo[(i + 1) % 3];
        if (i % 16 == 5) p[(i + 2) % 3] = box.hi[(i + 2) % 3];
        pts.push_back(p);
    }
    for (int c = 0; c < 8; ++c)
        pts.emplace_back(c & 1 ? box.hi[0] : box.lo[0], c & 2 ? box.hi[1] : box.lo[1], c & 4 ? box.hi[2] : box.lo[2]);
    return pts;
}

/// The quotient sum p B / sum B and its derivatives from the brute-force sums.
void bruteQuotient(const BruteSums& s, int c, double& v, double g[3], double h[6])
{
    const double iw = 1.0 / s.w[0];
    v = s.n[c][0] * iw;
    for (int a = 0; a < 3; ++a) g[a] = (s.n[c][1 + a] - v * s.w[1 + a]) * iw;
    static const int ha[6] = {0, 1, 2, 0, 0, 1}, hb[6] = {0, 1, 2, 1, 2, 2};
    for (int q = 0; q < 6; ++q)
        h[q] = (s.n[c][4 + q] - v * s.w[4 + q] - g[ha[q]] * s.w[1 + hb[q]] - g[hb[q]] * s.w[1 + ha[q]]) * iw;
}

struct Config {
    Coord origin;
    int rootSize;
    Coord counts;
    int splits;
};

} // namespace

TEST(TestBrickField, MatchesBruteForceOnRandomTLattices)
{
    // Unbalanced random octrees (knot vectors mixing spacings 1..8), roots of 4 (blocks across
    // roots, a partial last block), 8 and 16 (spacings wider than a block), negative origins;
    // and roots of 64, beyond the leaf locator's maps, whose knots come from walks through
    // the octree instead of the face masks.
    const Config configs[] = {{Coord(0), 8, Coord(2, 2, 1), 30},
                              {Coord(-8, 16, -24), 4, Coord(3, 2, 5), 40},
                              {Coord(8, -16, 0), 16, Coord(1, 2, 1), 45},
                              {Coord(0), 8, Coord(1, 1, 1), 0},
                              {Coord(0, -64, 8), 64, Coord(1, 2, 1), 50}};
    std::mt19937_64 rng(23);
    size_t rational = 0, quantised = 0;
    for (const Config& cf : configs)
        for (int channels : {1, 3}) {
            TLattice lat = randomLattice(rng, cf.origin, cf.rootSize, cf.counts, cf.splits);
            ASSERT_TRUE(lat.validate().empty());
            const std::vector<double> cv = randomControl(rng, lat.anchorCount() * size_t(channels));
            BrickField f;
            f.build(lat, cv.data(), channels);
            EXPECT_EQ(f.channels(), channels);
            rational += f.rationalBrickCount();
            quantised += f.quantisedBrickCount();
            double ev = 0, eg = 0, eh = 0, q = 0, raw = 0;
            for (int c = 0; c < channels; ++c) q = std::max(q, f.quantisationError(c));
            // 16-bit coefficients: about 1/131068 of a set's range (here up to 3) per
            // coefficient, more through a denominator.
            EXPECT_GT(q, 0.0);
            EXPECT_LT(q, 2e-4) << "root " << cf.rootSize << ", channels " << channels;
            for (const Vec3d& p : testPoints(rng, lat.domain(), 600)) {
                EvalResult r;
                ASSERT_TRUE(f.eval(p, 2, r)) << p;
                const BruteSums s = bruteSums(lat, cv, channels, p);
                for (int c = 0; c < channels; ++c) {
                    double v, g[3], h[6];
                    bruteQuotient(s, c, v, g, h);
                    ev = std::max(ev, std::abs(r.value[c] - v) - f.quantisationError(c));
                    raw = std::max(raw, std::abs(r.value[c] - v));
                    for (int a = 0; a < 3; ++a) eg = std::max(eg, std::abs(r.grad[c][a] - g[a]));
                    for (int q = 0; q < 6; ++q) eh = std::max(eh, std::abs(r.hess[c][q] - h[q]));
                }
                // Lower orders give the same value (and gradient).
                EvalResult r0, r1;
                f.eval(p, 0, r0);
                f.eval(p, 1, r1);
                for (int c = 0; c < channels; ++c) {
                    EXPECT_EQ(r0.value[c], r.value[c]);
                    EXPECT_EQ(r1.value[c], r.value[c]);
                    for (int a = 0; a < 3; ++a) EXPECT_EQ(r1.grad[c][a], r.grad[c][a]);
                }
            }
            // Values within the quantisation bound plus float rounding (about 1e-7 of their
            // scale: control values in [-1, 2]); derivatives: the coefficients' errors times
            // the sums of the weights' derivatives, which scale with 1 / cell size.
            EXPECT_LT(ev, 2e-6) << "root " << cf.rootSize << ", channels " << channels;
            EXPECT_GT(raw, 0.25 * q) << "the reported bound is not loose";
            EXPECT_LT(eg, 2e-5 + 8 * q) << "root " << cf.rootSize << ", channels " << channels;
            EXPECT_LT(eh, 2e-4 + 32 * q) << "root " << cf.rootSize << ", channels " << channels;
        }
    EXPECT_GT(rational, 0u) << "T-junctions must give rational bricks";
    EXPECT_GT(quantised, 0u);
}

TEST(TestBrickField, DerivativesMatchFiniteDifferences)
{
    std::mt19937_64 rng(5);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 1, 1), 25);
    const std::vector<double> cv = randomControl(rng, lat.anchorCount());
    BrickField f;
    f.build(lat, cv.data(), 1);
    const double h = 1e-4;
    lattice::IntBox inner = lat.domain();
    for (int a = 0; a < 3; ++a) {
        inner.lo[a] += 1;
        inner.hi[a] -= 1;
    }
    for (int i = 0; i < 300; ++i) {
        const Vec3d p = randomPoint(rng, inner);
        EvalResult r;
        f.eval(p, 2, r);
        for (int a = 0; a < 3; ++a) {
            Vec3d lo = p, hi = p;
            lo[a] -= h;
            hi[a] += h;
            EvalResult rl, rh;
            f.eval(lo, 1, rl);
            f.eval(hi, 1, rh);
            // Central differences, except across a knot plane (C2 there, but the third
            // derivative jumps): compared where both sides lie in the same unit interval.
            if (std::floor(lo[a]) != std::floor(hi[a])) continue;
            EXPECT_NEAR(r.grad[0][a], (rh.value[0] - rl.value[0]) / (2 * h), 2e-3);
            EXPECT_NEAR(r.hess[0][a], (rh.grad[0][a] - rl.grad[0][a]) / (2 * h), 2e-2);
        }
    }
}

TEST(TestBrickField, BoundsHoldTheFieldAndAreTight)
{
    std::mt19937_64 rng(31);
    TLattice lat = randomLattice(rng, Coord(0, 0, -16), 8, Coord(3, 2, 2), 35);
    // Constant 0.5, except one anchor at 3: far from it the bounds must be exactly [0.5, 0.5].
    std::vector<double> cv(lat.anchorCount(), 0.5);
    size_t spike = 0;
    for (size_t a = 0; a < lat.anchorCount(); ++a)
        if (!lat.anchors()[a].isPhantom() && lat.anchors()[a].position == Coord(12, 4, 0)) spike = a;
    cv[spike] = 3.0;
    BrickField f;
    f.build(lat, cv.data(), 1);
    const double q = f.quantisationError(0); // bounds hold the quantised field
    EXPECT_LT(q, 1e-4);
    const lattice::IntBox& sup = lat.support(spike);
    size_t far = 0, near = 0;
    for (int i = 0; i < 400; ++i) {
        const Vec3d lo = randomPoint(rng, lat.domain());
        const Vec3d hi = lo + Vec3d(std::uniform_real_distribution<double>(0.1, 9.0)(rng));
        double mn = 0, mx = 0;
        ASSERT_TRUE(f.valueBounds(lo, hi, &mn, &mx));
        EXPECT_GE(mn, 0.5 - q - 1e-6);
        EXPECT_LE(mx, 3.0 + q + 1e-6);
        for (int q = 0; q < 30; ++q) {
            Vec3d p;
            for (int a = 0; a < 3; ++a)
                p[a] = std::min(std::uniform_real_distribution<double>(lo[a], hi[a])(rng), double(lat.domain().hi[a]));
            EvalResult r;
            f.eval(p, 0, r);
            EXPECT_GE(r.value[0], mn - 1e-6);
            EXPECT_LE(r.value[0], mx + 1e-6);
        }
        bool meets = true;
        for (int a = 0; a < 3; ++a) meets = meets && lo[a] < sup.hi[a] + 4 && sup.lo[a] - 4 < hi[a];
        if (!meets) {
            ++far;
            EXPECT_NEAR(mn, 0.5, q);
            EXPECT_NEAR(mx, 0.5, q);
        } else if (mx > 0.6) {
            ++near;
        }
    }
    EXPECT_GT(far, 50u);
    EXPECT_GT(near, 0u);
    double mn = 0, mx = 0;
    EXPECT_FALSE(f.valueBounds(Vec3d(100), Vec3d(101), &mn, &mx));
}

TEST(TestBrickField, CellUpperBoundsHoldEveryValueOfTheCell)
{
    // Random T-lattices (rational bricks at T-junctions), 1 and 3 channels, eager and lazy,
    // half the anchors at the background 0 (the outside of a fog volume): the bound of a
    // point's cell is above the value at every point of its voxel (a voxel lies in one cell
    // of any spacing), and within a byte step of the brick's values; evalBelow evaluates
    // exactly as eval, or bounds exactly as upperBound, and only below its threshold.
    size_t bounded = 0, evaluated = 0, zeroCells = 0;
    for (int trial = 0; trial < 4; ++trial) {
        std::mt19937_64 rng(90 + trial);
        const int channels = trial % 2 ? 3 : 1;
        TLattice lat = randomLattice(rng, Coord(-8, 0, 16), 8, Coord(3, 2, 2), 60);
        std::vector<double> cv = randomControl(rng, lat.anchorCount() * size_t(channels));
        for (size_t a = 0; a < lat.anchorCount(); ++a)
            if (lat.anchors()[a].position[1] < 8)
                for (int c = 0; c < channels; ++c) cv[a * size_t(channels) + size_t(c)] = 0.0;
        double cmax = 0.0, cmin = 0.0;
        for (double v : cv) {
            cmax = std::max(cmax, v);
            cmin = std::min(cmin, v);
        }
        BrickField eager, lazy;
        eager.build(lat, cv.data(), channels);
        const lattice::LeafLocator locator(lat, true);
        lazy.buildLazy(locator, lat.anchorKeys(), lat.domain(), lat.rootSize(), cv, channels, true);
        ASSERT_GT(eager.rationalBrickCount(), 0u);
        for (const BrickField* f : {&eager, &lazy})
            for (const Vec3d& p : testPoints(rng, lat.domain(), 1500)) {
                for (int c = 0; c < channels; ++c) {
                    double ub = 0.0;
                    if (!f->upperBound(p, c, ub)) continue; // a float brick with a denominator
                    EXPECT_LE(ub, cmax + (cmax - cmin) / 255.0 + 1e-4) << p;
                    if (ub < 2.0 * (cmax - cmin) / 255.0) ++zeroCells; // two byte steps above 0
                    Vec3d v0;
                    for (int a = 0; a < 3; ++a)
                        v0[a] = std::min(std::floor(p[a]), double(lat.domain().hi[a] - 1));
                    for (int k = 0; k < 9; ++k) {
                        Vec3d q = k == 0 ? p : v0 + Vec3d(std::uniform_real_distribution<double>(0.0, 1.0)(rng),
                                                          std::uniform_real_distribution<double>(0.0, 1.0)(rng),
                                                          std::uniform_real_distribution<double>(0.0, 1.0)(rng));
                        EvalResult r;
                        ASSERT_TRUE(f->eval(q, 0, r));
                        EXPECT_LE(r.value[c], ub) << "trial " << trial << ", channel " << c << " at " << q
                                                  << " in the cell of " << p;
                    }
                }
                EvalResult r, rb;
                ASSERT_TRUE(f->eval(p, 0, r));
                const double below = std::uniform_real_distribution<double>(-0.5, 1.0)(rng);
                bool isBounded = false;
                ASSERT_TRUE(f->evalBelow(p, below, rb, isBounded));
                if (isBounded) {
                    ++bounded;
                    double ub = 0.0;
                    ASSERT_TRUE(f->upperBound(p, 0, ub));
                    EXPECT_EQ(rb.value[0], ub);
                    EXPECT_LT(ub, below);
                    EXPECT_LT(r.value[0], below);
                } else {
                    ++evaluated;
                    EXPECT_EQ(std::memcmp(&r, &rb, sizeof(EvalResult)), 0) << p;
                }
            }
        EvalResult r;
        bool b = false;
        EXPECT_FALSE(eager.evalBelow(Vec3d(-100.0), 0.0, r, b));
        double ub = 0.0;
        EXPECT_FALSE(eager.upperBound(Vec3d(-100.0), 0, ub));
    }
    EXPECT_GT(bounded, 500u);
    EXPECT_GT(evaluated, 500u);
    EXPECT_GT(zeroCells, 100u) << "cells of background anchors are bounded near 0";
}

TEST(TestBrickField, ConstantFieldsStoreNoBricks)
{
    std::mt19937_64 rng(2);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 2), 30);
    const std::vector<double> cv(lat.anchorCount() * 3, 0.25);
    BrickField f;
    f.build(lat, cv.data(), 3);
    EXPECT_EQ(f.brickCount(), 0u);
    EXPECT_EQ(f.blockCount(), 8u);
    for (const Vec3d& p : testPoints(rng, lat.domain(), 200)) {
        EvalResult r;
        ASSERT_TRUE(f.eval(p, 2, r));
        for (int c = 0; c < 3; ++c) {
            EXPECT_EQ(r.value[c], 0.25);
            for (int a = 0; a < 3; ++a) EXPECT_EQ(r.grad[c][a], 0.0);
        }
    }
}

TEST(TestBrickField, SameBitsForAnyThreadCountAndFalseOutside)
{
    std::mt19937_64 rng(44);
    TLattice lat = randomLattice(rng, Coord(-16, 0, 0), 8, Coord(4, 3, 2), 120);
    const std::vector<double> cv = randomControl(rng, lat.anchorCount());
    BrickField a, b;
    a.build(lat, cv.data(), 1, true);
    b.build(lat, cv.data(), 1, false);
    ASSERT_EQ(a.coefficientCount(), b.coefficientCount());
    ASSERT_EQ(a.brickCount(), b.brickCount());
    for (const Vec3d& p : testPoints(rng, lat.domain(), 2000)) {
        EvalResult ra, rb;
        a.eval(p, 2, ra);
        b.eval(p, 2, rb);
        EXPECT_EQ(std::memcmp(&ra, &rb, sizeof(EvalResult)), 0) << p;
    }
    EvalResult r;
    r.value[0] = 7.0;
    EXPECT_FALSE(a.eval(Vec3d(-16.5, 1, 1), 0, r));
    EXPECT_FALSE(a.eval(Vec3d(0, 24.001, 1), 0, r));
    EXPECT_EQ(r.value[0], 7.0);
    EXPECT_TRUE(a.eval(Vec3d(16, 24, 16), 0, r));
}

TEST(TestBrickField, LazyFieldSumsTheEagerBricksOnFirstUse)
{
    // A lazy field sums a block's brick on its first evaluation, from several threads at once
    // here: every value and derivative is the eager field's, bit for bit, whichever thread
    // sums a brick; its cheap bounds sum nothing and hold the coefficient bounds; once every
    // brick is summed, the counts are the eager field's.
    for (int trial = 0; trial < 4; ++trial) {
        std::mt19937_64 rng(70 + trial);
        const int channels = trial % 2 ? 3 : 1;
        TLattice lat = randomLattice(rng, Coord(-8, 16, 0), 8, Coord(3, 2, 3), 90);
        std::vector<double> cv = randomControl(rng, lat.anchorCount() * size_t(channels));
        if (trial >= 2) // float values: the field keeps them in float
            for (double& v : cv) v = double(float(v));
        // Constant regions: blocks whose anchors all share a value are constant, lazy or not.
        for (size_t a = 0; a < lat.anchorCount(); ++a)
            if (lat.anchors()[a].position[0] > 8)
                for (int c = 0; c < channels; ++c) cv[a * size_t(channels) + size_t(c)] = 0.25;
        BrickField eager, lazy;
        eager.build(lat, cv.data(), channels);
        const lattice::LeafLocator locator(lat, trial % 2 == 0);
        lazy.buildLazy(locator, lat.anchorKeys(), lat.domain(), lat.rootSize(), cv, channels, trial % 2 == 0);
        ASSERT_GT(eager.brickCount(), 0u);
        EXPECT_EQ(lazy.builtBrickCount(), 0u);
        EXPECT_GE(lazy.brickCount(), eager.brickCount());

        // Cheap bounds: no brick summed, and they hold the coefficient bounds.
        for (int i = 0; i < 200; ++i) {
            const Vec3d lo = randomPoint(rng, lat.domain());
            const Vec3d hi = lo + Vec3d(std::uniform_real_distribution<double>(0.1, 12.0)(rng));
            double emn[3], emx[3], cmn[3], cmx[3];
            ASSERT_TRUE(eager.valueBounds(lo, hi, emn, emx));
            ASSERT_TRUE(lazy.valueBounds(lo, hi, cmn, cmx, BrickField::Bounds::Cheap));
            for (int c = 0; c < channels; ++c) {
                EXPECT_LE(cmn[c], emn[c]);
                EXPECT_GE(cmx[c], emx[c]);
            }
        }
        EXPECT_EQ(lazy.builtBrickCount(), 0u);

        const std::vector<Vec3d> pts = testPoints(rng, lat.domain(), 3000);
        std::vector<EvalResult> re(pts.size()), rl(pts.size());
        for (size_t i = 0; i < pts.size(); ++i) ASSERT_TRUE(eager.eval(pts[i], 2, re[i]));
        tbb::parallel_for(size_t(0), pts.size(), [&](size_t i) { lazy.eval(pts[i], 2, rl[i]); });
        for (size_t i = 0; i < pts.size(); ++i)
            ASSERT_EQ(std::memcmp(&re[i], &rl[i], sizeof(EvalResult)), 0) << "trial " << trial << " at " << pts[i];
        EXPECT_GT(lazy.builtBrickCount(), 0u);

        // Coefficient bounds sum what they meet and equal the eager field's.
        for (int i = 0; i < 100; ++i) {
            const Vec3d lo = randomPoint(rng, lat.domain()), hi = lo + Vec3d(3.5);
            double emn[3], emx[3], lmn[3], lmx[3];
            ASSERT_TRUE(eager.valueBounds(lo, hi, emn, emx));
            ASSERT_TRUE(lazy.valueBounds(lo, hi, lmn, lmx));
            for (int c = 0; c < channels; ++c) {
                EXPECT_EQ(lmn[c], emn[c]);
                EXPECT_EQ(lmx[c], emx[c]);
            }
        }
        lazy.buildAllBricks(trial % 2 == 1);
        EXPECT_EQ(lazy.brickCount(), eager.brickCount());
        EXPECT_EQ(lazy.builtBrickCount(), eager.brickCount());
        EXPECT_EQ(lazy.coefficientCount(), eager.coefficientCount());
        EXPECT_EQ(lazy.rationalBrickCount(), eager.rationalBrickCount());
        EXPECT_EQ(lazy.quantisedBrickCount(), eager.quantisedBrickCount());
        for (int c = 0; c < channels; ++c) EXPECT_EQ(lazy.quantisationError(c), eager.quantisationError(c));
        EXPECT_GT(lazy.memoryBytes(), eager.memoryBytes()); // it keeps its sources
    }
}

TEST(TestBrickField, NoRationalBricksWithoutTJunctions)
{
    // A uniform lattice is the clamped tensor-product B-spline: the basis sums to one and
    // every brick is polynomial (no denominator).
    std::mt19937_64 rng(8);
    TLattice lat(Coord(-4, 8, 0), 4, Coord(3, 2, 2));
    lat.refineUniform(2);
    lat.build();
    const std::vector<double> cv = randomControl(rng, lat.anchorCount());
    BrickField f;
    f.build(lat, cv.data(), 1);
    EXPECT_GT(f.brickCount(), 0u);
    EXPECT_EQ(f.rationalBrickCount(), 0u);
    for (const Vec3d& p : testPoints(rng, lat.domain(), 300)) {
        EvalResult r;
        f.eval(p, 0, r);
        const BruteSums s = bruteSums(lat, cv, 1, p);
        EXPECT_NEAR(s.w[0], 1.0, 1e-12);
        EXPECT_NEAR(r.value[0], s.n[0][0], f.quantisationError(0) + 2e-6);
    }
}

TEST(TestBrickField, ModelReadAsBricksEvaluatesLikeBezier)
{
    // Extraction::Bricks through the model's API (masked and batched evaluation, a .ts read)
    // agrees with the eager Bezier model to the 16-bit bound plus float rounding.
    std::mt19937_64 rng(12);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 30);
    const std::vector<double> cv = randomControl(rng, lat.anchorCount() * 3);
    model::TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    m.activeBlocks().setActive(openvdb::Coord(0, 0, 0));
    m.activeBlocks().setActive(openvdb::Coord(1, 1, 0));
    m.addAttribute(model::Attribute("Cd", model::AttributeType::Vec3, lat, {0.1, 0.2, 0.3}, cv,
                                    model::Precision::Float32, true, model::Extraction::Eager));
    const std::string path = ::testing::TempDir() + "bricks_" + std::to_string(::getpid()) + ".ts";
    io::writeModel(m, path);
    io::ReadOptions ro;
    ro.extraction = model::Extraction::Bricks;
    const model::TSplineVolume b = io::readModel(path, ro);
    std::remove(path.c_str());
    ASSERT_NE(b.attribute(0).bricks(), nullptr);
    EXPECT_EQ(b.attribute(0).extraction(), model::Extraction::Bricks);
    EXPECT_EQ(m.attribute(0).bricks(), nullptr);
    const std::vector<Vec3d> pts = testPoints(rng, lat.domain(), 500);
    std::vector<EvalResult> rb(pts.size()), re(pts.size());
    b.evalIndexBatch(0, pts.data(), pts.size(), 1, rb.data(), true);
    m.evalIndexBatch(0, pts.data(), pts.size(), 1, re.data(), true);
    size_t background = 0;
    for (size_t i = 0; i < pts.size(); ++i) {
        EvalResult one;
        EXPECT_EQ(b.evalIndex(0, pts[i], 1, one, true), m.isActiveAt(pts[i]));
        if (!m.isActiveAt(pts[i])) ++background;
        for (int c = 0; c < 3; ++c) {
            EXPECT_EQ(one.value[c], rb[i].value[c]);
            const double q = b.attribute(0).bricks()->quantisationError(c);
            EXPECT_NEAR(rb[i].value[c], re[i].value[c], q + 2e-6) << pts[i];
            for (int a = 0; a < 3; ++a) EXPECT_NEAR(rb[i].grad[c][a], re[i].grad[c][a], 2e-5 + 8 * q);
        }
    }
    EXPECT_GT(background, 50u);
    EXPECT_LT(background, pts.size() - 50);
}

TEST(TestBrickField, EvaluationOnlyReadHoldsTheSameBricksAndRefusesToWrite)
{
    // ReadOptions::evaluationOnly builds the bricks from the octree and anchor keys alone
    // (knots from leaf lookups, no lattice build): the same values, bit for bit, as bricks
    // built from the fully built lattice; the attribute keeps no control values.
    std::mt19937_64 rng(31);
    TLattice lat = randomLattice(rng, Coord(-8, 0, 8), 8, Coord(3, 2, 2), 60);
    const std::vector<double> cv = randomControl(rng, lat.anchorCount());
    model::TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    model::Attribute attr("density", model::AttributeType::Float, lat, {0.0}, cv);
    attr.quantise(0.01); // the coded form vdb2ts writes
    m.addAttribute(std::move(attr));
    const std::string path = ::testing::TempDir() + "evalonly_" + std::to_string(::getpid()) + ".ts";
    io::writeModel(m, path);
    io::ReadOptions full, lean;
    full.extraction = lean.extraction = model::Extraction::Bricks;
    lean.evaluationOnly = true;
    const model::TSplineVolume a = io::readModel(path, full), b = io::readModel(path, lean);
    std::remove(path.c_str());
    ASSERT_NE(b.attribute(0).bricks(), nullptr);
    EXPECT_TRUE(b.attribute(0).isEvaluationOnly());
    EXPECT_FALSE(a.attribute(0).isEvaluationOnly());
    EXPECT_TRUE(b.attribute(0).controlValues().empty());
    // The evaluation-only bricks are summed on first use (lazy): all of them, then compare.
    EXPECT_EQ(b.attribute(0).bricks()->builtBrickCount(), 0u);
    b.attribute(0).bricks()->buildAllBricks();
    EXPECT_EQ(b.attribute(0).bricks()->coefficientCount(), a.attribute(0).bricks()->coefficientCount());
    EXPECT_EQ(b.attribute(0).bricks()->brickCount(), a.attribute(0).bricks()->brickCount());
    for (const Vec3d& p : testPoints(rng, lat.domain(), 400)) {
        EvalResult ra, rb;
        ASSERT_TRUE(a.attribute(0).bricks()->eval(p, 2, ra));
        ASSERT_TRUE(b.attribute(0).bricks()->eval(p, 2, rb));
        EXPECT_EQ(ra.value[0], rb.value[0]) << p;
        for (int k = 0; k < 3; ++k) EXPECT_EQ(ra.grad[0][k], rb.grad[0][k]);
        for (int k = 0; k < 6; ++k) EXPECT_EQ(ra.hess[0][k], rb.hess[0][k]);
    }
    EXPECT_THROW(io::writeModel(b, path + ".out"), ValueError);
    EXPECT_NE(::access((path + ".out").c_str(), F_OK), 0) << "no file is left";
    model::Attribute copy = b.attribute(0);
    EXPECT_THROW(copy.setControlValues({}), ValueError);
    EXPECT_THROW(copy.quantise(0.1), ValueError);
}
