// SPDX-License-Identifier: Apache-2.0
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/model/TSplineVolume.h>

#include <gtest/gtest.h>
#include <tbb/parallel_for.h>

#include <tsvdb/math/BSpline.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <numeric>

using namespace tsvdb;
using namespace tsvdb::test;
using model::Attribute;
using model::AttributeType;
using model::EvalResult;
using model::Precision;
using model::TSplineVolume;

namespace {

// ---------------------------------------------------------------------------------------
// Independent reference: a clamped tensor-product cubic B-spline evaluated with de Boor's
// algorithm, derivatives through the derivative control polygon.

struct Spline1D {
    std::vector<double> knots; // global, clamped: multiplicity 4 at both ends
    int n() const { return int(knots.size()) - 4; }
};

// de Boor for degree p on coefficients c (size knots.size() - p - 1) at u.
double deBoor(const std::vector<double>& t, std::vector<double> c, int p, double u)
{
    const int m = int(t.size());
    int k = p;
    while (k + 1 < m - p - 1 && u >= t[size_t(k + 1)]) ++k; // span t_k <= u < t_{k+1}
    std::vector<double> d(static_cast<size_t>(p + 1));
    for (int j = 0; j <= p; ++j) d[size_t(j)] = c[size_t(j + k - p)];
    for (int r = 1; r <= p; ++r)
        for (int j = p; j >= r; --j) {
            const double den = t[size_t(j + 1 + k - r)] - t[size_t(j + k - p)];
            const double al = den > 0 ? (u - t[size_t(j + k - p)]) / den : 0.0;
            d[size_t(j)] = (1 - al) * d[size_t(j - 1)] + al * d[size_t(j)];
        }
    return d[size_t(p)];
}

// Value of the order-th derivative of the cubic spline with coefficients c.
double evalDeriv(const std::vector<double>& t, std::vector<double> c, int order, double u)
{
    std::vector<double> tt = t;
    int p = 3;
    for (int o = 0; o < order; ++o) {
        std::vector<double> q(c.size() - 1);
        for (size_t i = 0; i + 1 < c.size(); ++i) {
            const double den = tt[i + size_t(p) + 1] - tt[i + 1];
            q[i] = den > 0 ? p * (c[i + 1] - c[i]) / den : 0.0;
        }
        c = q;
        tt = std::vector<double>(tt.begin() + 1, tt.end() - 1);
        --p;
    }
    return deBoor(tt, c, p, u);
}

struct TensorRef {
    Spline1D ax[3];
    std::vector<double> coef; // i + nx*(j + ny*k)
    double eval(const Vec3d& p, int dx, int dy, int dz) const
    {
        const int nx = ax[0].n(), ny = ax[1].n(), nz = ax[2].n();
        std::vector<double> tmpYZ(static_cast<size_t>(ny * nz));
        for (int k = 0; k < nz; ++k)
            for (int j = 0; j < ny; ++j) {
                std::vector<double> row(static_cast<size_t>(nx));
                for (int i = 0; i < nx; ++i) row[size_t(i)] = coef[size_t(i + nx * (j + ny * k))];
                tmpYZ[size_t(j + ny * k)] = evalDeriv(ax[0].knots, row, dx, p[0]);
            }
        std::vector<double> tmpZ(static_cast<size_t>(nz));
        for (int k = 0; k < nz; ++k) {
            std::vector<double> col(tmpYZ.begin() + ny * k, tmpYZ.begin() + ny * (k + 1));
            tmpZ[size_t(k)] = evalDeriv(ax[1].knots, col, dy, p[1]);
        }
        return evalDeriv(ax[2].knots, tmpZ, dz, p[2]);
    }
};

// Index of an anchor in the tensor product: phantom -1 -> 0, vertex k -> k+1, phantom +1 -> n+2.
int tensorIndex(int32_t pos, int8_t ph, int32_t lo, int32_t h, int ncell)
{
    if (ph < 0) return 0;
    if (ph > 0) return ncell + 2;
    return (pos - lo) / h + 1;
}

TSplineVolume makeModel(const TLattice& lat, int channels, std::mt19937_64& rng,
                        std::vector<double>* controlOut = nullptr)
{
    TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    Attribute a("f", channels == 3 ? AttributeType::Vec3 : AttributeType::Float, lat,
                std::vector<double>(size_t(channels), 0.0), Precision::Float64);
    std::vector<double> cv(a.lattice().anchorCount() * size_t(channels));
    std::uniform_real_distribution<double> uni(-1, 1);
    for (double& v : cv) v = uni(rng);
    a.setControlValues(cv);
    if (controlOut) *controlOut = cv;
    m.addAttribute(std::move(a));
    return m;
}

/// Every integer point of @a dom (its upper faces included) and @a random points inside it.
std::vector<Vec3d> gridAndRandomPoints(const lattice::IntBox& dom, int random, std::mt19937_64& rng)
{
    std::vector<Vec3d> pts;
    for (int z = dom.lo[2]; z <= dom.hi[2]; ++z)
        for (int y = dom.lo[1]; y <= dom.hi[1]; ++y)
            for (int x = dom.lo[0]; x <= dom.hi[0]; ++x) pts.emplace_back(x, y, z);
    for (int i = 0; i < random; ++i) pts.push_back(randomPoint(rng, dom));
    return pts;
}

} // namespace

TEST(TestTSplineVolume, MatchesTensorProductBSplineWithoutTJunctions)
{
    std::mt19937_64 rng(42);
    TLattice lat(Coord(-4, 8, 0), 4, Coord(3, 2, 2));
    lat.refineUniform(2); // 6 x 4 x 4 cells of 2 voxels: no T-junctions
    lat.build();
    std::vector<double> cv;
    TSplineVolume m = makeModel(lat, 1, rng, &cv);
    EXPECT_EQ(m.attribute(0).field().rationalElementCount(), 0u); // basis sums to one

    const auto dom = lat.domain();
    TensorRef ref;
    int ncell[3];
    for (int a = 0; a < 3; ++a) {
        ncell[a] = (dom.hi[a] - dom.lo[a]) / 2;
        auto& k = ref.ax[a].knots;
        k.assign(3, double(dom.lo[a]));
        for (int i = 0; i <= ncell[a]; ++i) k.push_back(dom.lo[a] + 2.0 * i);
        for (int r = 0; r < 3; ++r) k.push_back(double(dom.hi[a]));
    }
    const int nx = ref.ax[0].n(), ny = ref.ax[1].n(), nz = ref.ax[2].n();
    ASSERT_EQ(size_t(nx * ny * nz), lat.anchorCount());
    ref.coef.assign(size_t(nx * ny * nz), 0.0);
    for (size_t a = 0; a < lat.anchorCount(); ++a) {
        const auto& an = lat.anchors()[a];
        int idx[3];
        for (int d = 0; d < 3; ++d) idx[d] = tensorIndex(an.position[d], an.phantom[d], dom.lo[d], 2, ncell[d]);
        ref.coef[size_t(idx[0] + nx * (idx[1] + ny * idx[2]))] = cv[a];
    }

    const int orders[10][3] = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}, {2, 0, 0},
                               {0, 2, 0}, {0, 0, 2}, {1, 1, 0}, {1, 0, 1}, {0, 1, 1}};
    double maxErr[10] = {};
    for (int i = 0; i < 10000; ++i) {
        const Vec3d p = randomPoint(rng, dom);
        EvalResult r;
        ASSERT_TRUE(m.evalIndex(0, p, 2, r));
        const double got[10] = {r.value[0],   r.grad[0][0], r.grad[0][1], r.grad[0][2], r.hess[0][0],
                                r.hess[0][1], r.hess[0][2], r.hess[0][3], r.hess[0][4], r.hess[0][5]};
        for (int q = 0; q < 10; ++q)
            maxErr[q] = std::max(maxErr[q], std::abs(got[q] - ref.eval(p, orders[q][0], orders[q][1], orders[q][2])));
    }
    for (int q = 0; q < 10; ++q) EXPECT_LT(maxErr[q], 1e-12) << "derivative " << q;
    // The clamped boundary interpolates the corner control values.
    EvalResult r;
    m.evalIndex(0, Vec3d(dom.lo[0], dom.lo[1], dom.lo[2]), 0, r);
    EXPECT_NEAR(r.value[0], ref.coef[0], 1e-14);
}

TEST(TestTSplineVolume, PartitionOfUnityOnRandomLattices)
{
    std::mt19937_64 rng(9);
    for (int depth = 1; depth <= 3; ++depth) {
        for (int trial = 0; trial < 3; ++trial) {
            const int root = 8;
            TLattice lat = randomLattice(rng, Coord(0, -8, 8), root, Coord(2, 1, 1), 6 * depth * depth,
                                         root >> depth);
            TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
            Attribute a("ones", AttributeType::Float, lat, {1.0}, Precision::Float64);
            m.addAttribute(a);
            double maxDev = 0.0, minW = 1e9, maxWErr = 0.0;
            for (int i = 0; i < 3000; ++i) {
                const Vec3d p = randomPoint(rng, lat.domain());
                EvalResult r;
                m.evalIndex(0, p, 0, r);
                maxDev = std::max(maxDev, std::abs(r.value[0] - 1.0));
                // The denominator from Bezier extraction equals the brute-force basis sum.
                const BruteSums s = bruteSums(m.attribute(0).lattice(), m.attribute(0).controlValues(), 1, p);
                minW = std::min(minW, s.w[0]);
                maxWErr = std::max(maxWErr, std::abs(s.w[0] - m.attribute(0).field().basisSum(p)));
            }
            EXPECT_LT(maxDev, 1e-12);
            EXPECT_LT(maxWErr, 1e-12);
            EXPECT_GT(minW, 0.05) << "the basis must cover the domain";
        }
    }
}

TEST(TestTSplineVolume, BezierExtractionMatchesBruteForceOnTLattices)
{
    std::mt19937_64 rng(17);
    for (int trial = 0; trial < 4; ++trial) {
        TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 25);
        ASSERT_TRUE(lat.validate().empty());
        std::vector<double> cv;
        TSplineVolume m = makeModel(lat, 3, rng, &cv);
        EXPECT_GT(m.attribute(0).field().rationalElementCount(), 0u);
        for (int i = 0; i < 1500; ++i) {
            const Vec3d p = randomPoint(rng, lat.domain());
            EvalResult r;
            m.evalIndex(0, p, 1, r);
            const BruteSums s = bruteSums(m.attribute(0).lattice(), cv, 3, p);
            for (int c = 0; c < 3; ++c) {
                const double v = s.n[c][0] / s.w[0];
                EXPECT_NEAR(r.value[c], v, 1e-12);
                for (int a = 0; a < 3; ++a)
                    EXPECT_NEAR(r.grad[c][a], (s.n[c][1 + a] - v * s.w[1 + a]) / s.w[0], 1e-11);
            }
        }
    }
}

TEST(TestTSplineVolume, DerivativesMatchFiniteDifferences)
{
    std::mt19937_64 rng(23);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 1, 2), 30);
    TSplineVolume m = makeModel(lat, 1, rng);
    const double h = 1e-5;
    double gErr = 0, hErr = 0;
    static const int ha[6] = {0, 1, 2, 0, 0, 1}, hb[6] = {0, 1, 2, 1, 2, 2};
    for (int i = 0; i < 2000; ++i) {
        lattice::IntBox inner = lat.domain();
        Vec3d p = randomPoint(rng, inner);
        for (int a = 0; a < 3; ++a) p[a] = std::min(std::max(p[a], inner.lo[a] + 2 * h), inner.hi[a] - 2 * h);
        // Stay away from element faces, where the Hessian may jump (C1 at repeated knots).
        const int64_t e = lat.elementAt(p);
        const auto& eb = lat.elementBox(size_t(e));
        bool nearFace = false;
        for (int a = 0; a < 3; ++a) nearFace = nearFace || p[a] - eb.lo[a] < 3 * h || eb.hi[a] - p[a] < 3 * h;
        if (nearFace) continue;
        EvalResult r;
        m.evalIndex(0, p, 2, r);
        for (int a = 0; a < 3; ++a) {
            Vec3d pp = p, pm = p;
            pp[a] += h;
            pm[a] -= h;
            EvalResult rp, rm;
            m.evalIndex(0, pp, 1, rp);
            m.evalIndex(0, pm, 1, rm);
            gErr = std::max(gErr, std::abs(r.grad[0][a] - (rp.value[0] - rm.value[0]) / (2 * h)));
            for (int q = 0; q < 6; ++q)
                if (ha[q] == a)
                    hErr = std::max(hErr, std::abs(r.hess[0][q] - (rp.grad[0][hb[q]] - rm.grad[0][hb[q]]) / (2 * h)));
        }
    }
    EXPECT_LT(gErr, 1e-7);
    EXPECT_LT(hErr, 1e-6);
}

TEST(TestTSplineVolume, ContinuousAcrossCellFacesIncludingTJunctions)
{
    std::mt19937_64 rng(31);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 2), 40);
    TSplineVolume m = makeModel(lat, 1, rng);
    const auto dom = lat.domain();
    int tFaces = 0;
    double vJump = 0, gJump = 0;
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        const auto cb = lat.cellBox(c);
        for (int a = 0; a < 3; ++a) {
            if (cb.hi[a] == dom.hi[a]) continue;
            for (int k = 0; k < 4; ++k) {
                Vec3d p;
                for (int d = 0; d < 3; ++d)
                    p[d] = d == a ? cb.hi[a] : std::uniform_real_distribution<double>(cb.lo[d], cb.hi[d])(rng);
                Vec3d in = p, out = p;
                in[a] -= 1e-9;
                out[a] += 1e-9;
                const int32_t other = lat.cellAt(out);
                if (lat.cellBox(size_t(other)).extent()[0] != cb.extent()[0]) ++tFaces;
                EvalResult ri, ro;
                m.evalIndex(0, in, 1, ri);
                m.evalIndex(0, out, 1, ro);
                vJump = std::max(vJump, std::abs(ri.value[0] - ro.value[0]));
                for (int d = 0; d < 3; ++d) gJump = std::max(gJump, std::abs(ri.grad[0][d] - ro.grad[0][d]));
            }
        }
    }
    EXPECT_GT(tFaces, 20) << "the lattice should have faces with T-junctions";
    EXPECT_LT(vJump, 1e-8);
    EXPECT_LT(gJump, 1e-7);
}

TEST(TestTSplineVolume, WorldTransformAndChainRule)
{
    std::mt19937_64 rng(4);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(1), 6);
    TSplineVolume m = makeModel(lat, 1, rng);
    openvdb::math::Mat4d mat = openvdb::math::Mat4d::identity();
    mat.setToRotation(openvdb::math::Vec3d(1, 2, 3).unit(), 0.4);
    mat.preScale(openvdb::math::Vec3d(0.5, 0.25, 2.0));
    mat.setTranslation(openvdb::math::Vec3d(1, -2, 3));
    m.setIndexToWorld(mat);
    const double h = 1e-5;
    for (int i = 0; i < 200; ++i) {
        const Vec3d ijk(1 + 6 * (i % 7) / 7.0, 1 + 6 * (i % 5) / 5.0, 1 + 6 * (i % 3) / 3.0);
        const Vec3d xyz = m.indexToWorld(ijk);
        EXPECT_NEAR((m.worldToIndex(xyz) - ijk).length(), 0, 1e-12);
        EvalResult rw, ri;
        m.evalWorld(0, xyz, 2, rw);
        m.evalIndex(0, ijk, 0, ri);
        EXPECT_NEAR(rw.value[0], ri.value[0], 1e-14);
        for (int a = 0; a < 3; ++a) {
            Vec3d xp = xyz, xm = xyz;
            xp[a] += h;
            xm[a] -= h;
            EvalResult rp, rm;
            m.evalWorld(0, xp, 1, rp);
            m.evalWorld(0, xm, 1, rm);
            EXPECT_NEAR(rw.grad[0][a], (rp.value[0] - rm.value[0]) / (2 * h), 1e-6);
            EXPECT_NEAR(rw.hess[0][a], (rp.grad[0][a] - rm.grad[0][a]) / (2 * h), 1e-4);
        }
    }
    // Batched world evaluation equals the single-point path.
    std::vector<Vec3d> wp(300);
    for (size_t i = 0; i < wp.size(); ++i) wp[i] = m.indexToWorld(randomPoint(rng, lat.domain()));
    std::vector<EvalResult> wb(wp.size());
    m.evalWorldBatch(0, wp.data(), wp.size(), 2, wb.data());
    for (size_t i = 0; i < wp.size(); ++i) {
        EvalResult one;
        m.evalWorld(0, wp[i], 2, one);
        EXPECT_EQ(std::memcmp(&one, &wb[i], sizeof(one)), 0);
    }
    openvdb::math::Mat4d proj = openvdb::math::Mat4d::identity();
    proj(0, 3) = 0.1;
    EXPECT_THROW(m.setIndexToWorld(proj), ValueError);
    EXPECT_THROW(m.setIndexToWorld(openvdb::math::Mat4d::zero()), ValueError);
}

TEST(TestTSplineVolume, MaskAndBackground)
{
    std::mt19937_64 rng(8);
    TLattice lat(Coord(0), 16, Coord(1));
    TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    Attribute a("density", AttributeType::Float, lat, {0.25});
    a.setControlValues(std::vector<double>(a.lattice().anchorCount(), 2.0));
    m.addAttribute(a);
    m.activeBlocks().setActive(openvdb::Coord(0, 0, 0));
    EvalResult r;
    EXPECT_TRUE(m.evalIndex(0, Vec3d(3, 3, 3), 0, r));
    EXPECT_NEAR(r.value[0], 2.0, 1e-12);
    EXPECT_FALSE(m.evalIndex(0, Vec3d(12, 3, 3), 1, r)); // block (1,0,0) is inactive
    EXPECT_EQ(r.value[0], 0.25);
    EXPECT_EQ(r.grad[0][0], 0.0);
    EXPECT_TRUE(m.evalIndex(0, Vec3d(12, 3, 3), 0, r, /*masked=*/false));
    EXPECT_FALSE(m.evalIndex(0, Vec3d(-1, 3, 3), 0, r, false)); // outside the domain
    EXPECT_THROW(m.attributeIndex("colour"), LookupError);
    EXPECT_THROW(m.addAttribute(a), ValueError); // duplicate name
    TLattice other(Coord(8), 16, Coord(1));
    EXPECT_THROW(m.addAttribute(Attribute("x", AttributeType::Float, other, {0.0})), ValueError);

    // Batched evaluation equals single-point evaluation, threaded or not.
    std::vector<Vec3d> pts(5000);
    for (auto& p : pts) p = randomPoint(rng, lat.domain());
    std::vector<double> v1(pts.size()), v2(pts.size()), g(pts.size() * 3);
    m.valuesIndex(0, pts.data(), pts.size(), v1.data(), true, true);
    m.gradientsIndex(0, pts.data(), pts.size(), v2.data(), g.data(), true, false);
    for (size_t i = 0; i < pts.size(); ++i) {
        m.evalIndex(0, pts[i], 0, r);
        EXPECT_EQ(v1[i], r.value[0]);
        EXPECT_EQ(v2[i], r.value[0]);
    }
}

TEST(TestTSplineVolume, FloatCoefficientsAndBatchedEvaluation)
{
    std::mt19937_64 rng(77);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 40);
    // The same float-representable control values in a float32 and a float64 attribute.
    Attribute a32("c32", AttributeType::Vec3, lat, {0, 0, 0}, Precision::Float32);
    std::vector<double> cv(a32.lattice().anchorCount() * 3);
    std::uniform_real_distribution<double> uni(-1, 1);
    for (double& v : cv) v = double(float(uni(rng)));
    a32.setControlValues(cv);
    Attribute a64("c64", AttributeType::Vec3, lat, {0, 0, 0}, Precision::Float64);
    a64.setControlValues(cv);
    EXPECT_FALSE(a32.field().isDoublePrecision());
    EXPECT_TRUE(a64.field().isDoublePrecision());
    EXPECT_LT(a32.field().memoryBytes(), a64.field().memoryBytes());
    TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    m.addAttribute(a32);
    m.addAttribute(a64);
    m.activeBlocks().setActive(openvdb::Coord(0, 0, 0));
    m.activeBlocks().setActive(openvdb::Coord(1, 1, 0));

    std::vector<Vec3d> pts(4000);
    for (auto& p : pts) p = randomPoint(rng, lat.domain());
    pts[0] = Vec3d(-1, 0, 0); // outside the domain
    double maxV = 0, maxG = 0;
    for (size_t attr = 0; attr < 2; ++attr)
        for (int order = 0; order <= 2; ++order)
            for (bool masked : {false, true}) {
                std::vector<EvalResult> batch(pts.size());
                m.evalIndexBatch(attr, pts.data(), pts.size(), order, batch.data(), masked, attr == 0);
                for (size_t i = 0; i < pts.size(); ++i) {
                    EvalResult one;
                    m.evalIndex(attr, pts[i], order, one, masked);
                    ASSERT_EQ(std::memcmp(&one, &batch[i], sizeof(one)), 0) << "point " << i;
                }
            }
    for (const auto& p : pts) {
        EvalResult r32, r64;
        m.evalIndex(0, p, 1, r32, false);
        m.evalIndex(1, p, 1, r64, false);
        for (int c = 0; c < 3; ++c) {
            maxV = std::max(maxV, std::abs(r32.value[c] - r64.value[c]));
            for (int d = 0; d < 3; ++d) maxG = std::max(maxG, std::abs(r32.grad[c][d] - r64.grad[c][d]));
        }
    }
    EXPECT_LT(maxV, 2e-6); // float coefficients: relative error near 1e-7 of values of order 1
    EXPECT_LT(maxG, 2e-5);
    EXPECT_GT(maxV, 0.0);
}

TEST(TestTSplineVolume, LazyExtractionMatchesEagerAndBruteForceInAnyOrder)
{
    std::mt19937_64 rng(91);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 40);
    lat.build();
    size_t multi = 0;
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        const auto& ce = lat.cellElements(c);
        multi += size_t(ce.count[0]) * ce.count[1] * ce.count[2] > 1 ? 1 : 0;
    }
    ASSERT_GT(multi, 0u) << "the lattice must have cells cut into several elements";
    std::vector<double> cv(lat.anchorCount() * 3);
    std::uniform_real_distribution<double> uni(-1, 1);
    for (double& v : cv) v = uni(rng);
    for (Precision prec : {Precision::Float64, Precision::Float32}) {
        const Attribute eager("e", AttributeType::Vec3, lat, {0, 0, 0}, cv, prec);
        const Attribute lazy("l", AttributeType::Vec3, lat, {0, 0, 0}, cv, prec, true, model::Extraction::Lazy);
        const Attribute lazy2("l2", AttributeType::Vec3, lat, {0, 0, 0}, cv, prec, true, model::Extraction::Lazy);
        const Attribute lazyCopy = lazy2; // shares what either extracts
        TLattice cellsOnly = unbuiltCopy(lat);
        cellsOnly.build(/*elementAnchors=*/false);
        const Attribute lazy3("l3", AttributeType::Vec3, cellsOnly, {0, 0, 0}, cv, prec, true,
                              model::Extraction::Lazy);
        ASSERT_FALSE(lazy3.lattice().hasElementAnchors()) << "lazy extraction keeps the cell-anchor lattice";
        ASSERT_TRUE(lazy.field().isLazy());
        ASSERT_FALSE(eager.field().isLazy());
        EXPECT_EQ(lazy.field().extractedElementCount(), 0u);
        EXPECT_EQ(lazy.field().elementCount(), 0u) << "cells are cut into elements on first use";
        EXPECT_EQ(lazy.field().cutCellCount(), 0u);
        EXPECT_EQ(lazy.field().cellCount(), eager.field().cellCount());
        EXPECT_EQ(eager.field().cutCellCount(), eager.field().cellCount());

        // Value bounds neither extract nor depend on extraction, and contain the eager ones.
        for (int i = 0; i < 50; ++i) {
            const Vec3d a = randomPoint(rng, lat.domain()), b = randomPoint(rng, lat.domain());
            const Vec3d lo(std::min(a[0], b[0]), std::min(a[1], b[1]), std::min(a[2], b[2]));
            const Vec3d hi(std::max(a[0], b[0]), std::max(a[1], b[1]), std::max(a[2], b[2]));
            double emin[3], emax[3], lmin[3], lmax[3];
            ASSERT_TRUE(eager.field().valueBounds(lo, hi, emin, emax));
            for (const Attribute* l : {&lazy, &lazy3}) { // element anchors / root anchor lists
                ASSERT_TRUE(l->field().valueBounds(lo, hi, lmin, lmax));
                for (int c = 0; c < 3; ++c) {
                    EXPECT_LE(lmin[c], emin[c] + 1e-12);
                    EXPECT_GE(lmax[c], emax[c] - 1e-12);
                }
            }
            // And the lazy bounds are not the trivial range of all control values.
            if (i == 0) {
                ASSERT_TRUE(lazy3.field().valueBounds(lo, lo + Vec3d(0.5), lmin, lmax));
                for (int c = 0; c < 3; ++c) {
                    double amin = cv[size_t(c)], amax = cv[size_t(c)];
                    for (size_t a = 0; a < lat.anchorCount(); ++a) {
                        amin = std::min(amin, cv[a * 3 + size_t(c)]);
                        amax = std::max(amax, cv[a * 3 + size_t(c)]);
                    }
                    EXPECT_TRUE(lmin[c] > amin || lmax[c] < amax) << "channel " << c;
                }
            }
        }
        EXPECT_EQ(lazy.field().extractedElementCount(), 0u);
        EXPECT_EQ(lazy3.field().extractedElementCount(), 0u);

        // Lazy field 1: parallel, points in reverse; lazy field 2 (through a copy): serial, in
        // order. Both must give the same bits, and agree with the eager field and with brute
        // force (the eager field divides by the denominator in every element of a rational
        // cell, the lazy one per element, so those two agree to rounding).
        std::vector<Vec3d> pts(20000);
        for (auto& p : pts) p = randomPoint(rng, lat.domain());
        std::vector<EvalResult> r1(pts.size()), r2(pts.size());
        tbb::parallel_for(size_t(0), pts.size(), [&](size_t i) {
            const size_t j = pts.size() - 1 - i;
            ASSERT_TRUE(lazy.field().eval(pts[j], 2, r1[j]));
        });
        for (size_t i = 0; i < pts.size(); ++i) ASSERT_TRUE(lazyCopy.field().eval(pts[i], 2, r2[i]));
        for (size_t i = 0; i < pts.size(); i += 3) { // from the lattice without element anchors
            EvalResult r3;
            ASSERT_TRUE(lazy3.field().eval(pts[i], 2, r3));
            ASSERT_EQ(std::memcmp(&r3, &r2[i], sizeof(EvalResult)), 0) << "point " << i;
        }
        EXPECT_THROW(model::BezierField().build(cellsOnly, cv.data(), 3), std::invalid_argument);
        EXPECT_GT(lazy2.field().extractedElementCount(), 0u) << "the copy's extraction is shared";
        EXPECT_EQ(lazy2.field().extractedElementCount(), lazyCopy.field().extractedElementCount());
        EXPECT_LE(lazy.field().extractedElementCount(), lazy.field().elementCount());
        EXPECT_LE(lazy.field().elementCount(), eager.field().elementCount());
        EXPECT_GT(lazy.field().cutCellCount(), 0u);
        EXPECT_LE(lazy.field().cutCellCount(), lazy.field().cellCount());
        EXPECT_LE(lazy.field().rationalElementCount(), lazy.field().extractedElementCount());
        const double tol = prec == Precision::Float64 ? 1e-12 : 2e-6;
        double maxDiff = 0;
        for (size_t i = 0; i < pts.size(); ++i) {
            ASSERT_EQ(std::memcmp(&r1[i], &r2[i], sizeof(EvalResult)), 0) << "point " << i;
            EvalResult e;
            ASSERT_TRUE(eager.field().eval(pts[i], 2, e));
            for (int c = 0; c < 3; ++c) {
                maxDiff = std::max(maxDiff, std::abs(e.value[c] - r1[i].value[c]));
                for (int a = 0; a < 3; ++a) EXPECT_NEAR(e.grad[c][a], r1[i].grad[c][a], 100 * tol);
                for (int h = 0; h < 6; ++h) EXPECT_NEAR(e.hess[c][h], r1[i].hess[c][h], 1e4 * tol);
            }
            if (i % 20 == 0) {
                const BruteSums s = bruteSums(lazy.lattice(), lazy.controlValues(), 3, pts[i]);
                for (int c = 0; c < 3; ++c) EXPECT_NEAR(r1[i].value[c], s.n[c][0] / s.w[0], tol);
            }
        }
        EXPECT_LT(maxDiff, tol);
        // Points in cells cut into several elements were evaluated: the batch path too.
        std::vector<EvalResult> rb(pts.size());
        std::vector<uint8_t> inside(pts.size());
        lazy2.field().evalBatch(pts.data(), pts.size(), 2, rb.data(), inside.data());
        for (size_t i = 0; i < pts.size(); ++i)
            ASSERT_EQ(std::memcmp(&rb[i], &r2[i], sizeof(EvalResult)), 0) << "point " << i;
    }
}

TEST(TestTSplineVolume, StreamerGivesEvalBitsAndKeepsNothing)
{
    // The streaming evaluator extracts into its own scratch, one cell at a time: the values
    // of plain evaluation, bit for bit, on lattices with and without element anchors, with
    // rational and cut cells, for points on faces, breaks and the domain's upper faces (which
    // belong to the cell below), in any order; the field itself extracts nothing.
    std::mt19937_64 rng(33);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 40);
    lat.build();
    TLattice cellsOnly = unbuiltCopy(lat);
    cellsOnly.build(/*elementAnchors=*/false);
    const lattice::IntBox dom = lat.domain();
    std::vector<Vec3d> pts = gridAndRandomPoints(dom, 3000, rng);
    pts.emplace_back(-0.5, 1, 1);
    pts.emplace_back(1, 1, dom.hi[2] + 0.25);
    std::shuffle(pts.begin(), pts.end(), rng);
    std::uniform_real_distribution<double> uni(-1, 1);
    for (int ch : {1, 3}) {
        std::vector<double> cv(lat.anchorCount() * size_t(ch));
        for (double& v : cv) v = uni(rng);
        const AttributeType type = ch == 3 ? AttributeType::Vec3 : AttributeType::Float;
        for (Precision prec : {Precision::Float64, Precision::Float32})
            for (const TLattice* l : {&lat, &cellsOnly}) {
                const Attribute ref("r", type, *l, std::vector<double>(size_t(ch), 0.0), cv, prec, true,
                                    model::Extraction::Lazy);
                const Attribute streamed("s", type, *l, std::vector<double>(size_t(ch), 0.0), cv, prec, true,
                                         model::Extraction::Lazy);
                std::vector<double> vals(pts.size() * size_t(ch), 7.0);
                std::vector<uint8_t> inside(pts.size());
                model::BezierField::Streamer st(streamed.field());
                // In two calls: the second starts in the first's last cell.
                st.values(pts.data(), pts.size() / 2, vals.data(), inside.data());
                st.values(pts.data() + pts.size() / 2, pts.size() - pts.size() / 2, vals.data() + pts.size() / 2 * size_t(ch),
                          inside.data() + pts.size() / 2);
                EXPECT_EQ(streamed.field().extractedElementCount(), 0u);
                EXPECT_EQ(streamed.field().cutCellCount(), 0u);
                size_t out = 0;
                for (size_t i = 0; i < pts.size(); ++i) {
                    EvalResult r;
                    const bool in = ref.field().eval(pts[i], 0, r);
                    ASSERT_EQ(bool(inside[i]), in) << "point " << i;
                    if (!in) {
                        ++out;
                        for (int c = 0; c < ch; ++c) EXPECT_EQ(vals[i * size_t(ch) + size_t(c)], 7.0);
                        continue;
                    }
                    for (int c = 0; c < ch; ++c)
                        ASSERT_EQ(vals[i * size_t(ch) + size_t(c)], r.value[c])
                            << "point " << i << " (" << pts[i] << ") channel " << c;
                }
                EXPECT_EQ(out, 2u);
                EXPECT_GT(ref.field().rationalElementCount(), 0u) << "rational elements were evaluated";
                // An eager field evaluates directly.
                const Attribute eager("e", type, lat, std::vector<double>(size_t(ch), 0.0), cv, prec);
                model::BezierField::Streamer se(eager.field());
                std::vector<double> ev(pts.size() * size_t(ch));
                se.values(pts.data(), pts.size(), ev.data(), inside.data());
                for (size_t i = 0; i < pts.size(); i += 7) {
                    EvalResult r;
                    if (!eager.field().eval(pts[i], 0, r)) continue;
                    for (int c = 0; c < ch; ++c) ASSERT_EQ(ev[i * size_t(ch) + size_t(c)], r.value[c]);
                }
            }
    }
}

TEST(TestTSplineVolume, DirectStreamerMatchesCoxDeBoorBlendingFunctions)
{
    // The direct mode evaluates cells of few points from their anchors instead of extracting
    // them. Against an independent reference: every anchor's tensor-product Cox-de Boor
    // B-spline (math::evalCubicBasis), summed over all anchors and divided by their sum (the
    // normalised T-spline basis), at the grid points of a T-lattice with rational and cut
    // cells (one point per 1-voxel cell, up to 27 per 2-voxel cell: both paths run), its
    // domain's upper faces and random points; and against eval() of a double field.
    std::mt19937_64 rng(51);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 40);
    lat.build(/*elementAnchors=*/false);
    const lattice::IntBox dom = lat.domain();
    std::vector<Vec3d> pts = gridAndRandomPoints(dom, 1500, rng);
    std::shuffle(pts.begin(), pts.end(), rng);
    std::uniform_real_distribution<double> uni(-1, 1);
    for (int ch : {1, 3}) {
        std::vector<double> cv(lat.anchorCount() * size_t(ch));
        for (double& v : cv) v = uni(rng);
        const AttributeType type = ch == 3 ? AttributeType::Vec3 : AttributeType::Float;
        const Attribute attr("d", type, lat, std::vector<double>(size_t(ch), 0.0), cv, Precision::Float64, true,
                             model::Extraction::Lazy);
        std::vector<double> vals(pts.size() * size_t(ch), 7.0);
        std::vector<uint8_t> inside(pts.size());
        model::BezierField::Streamer st(attr.field(), /*direct=*/true);
        // Cell by cell, as the fit's measurement calls it, so that small cells go direct.
        std::vector<size_t> order(pts.size());
        std::iota(order.begin(), order.end(), size_t(0));
        std::sort(order.begin(), order.end(), [&](size_t a, size_t b) {
            return lat.cellAt(pts[a]) < lat.cellAt(pts[b]);
        });
        std::vector<Vec3d> sorted;
        for (size_t i : order) sorted.push_back(pts[i]);
        size_t direct = 0;
        for (size_t b = 0, e; b < sorted.size(); b = e) {
            for (e = b + 1; e < sorted.size() && lat.cellAt(sorted[e]) == lat.cellAt(sorted[b]); ++e) {}
            if (e - b <= model::BezierField::Streamer::kDirectPoints) direct += e - b;
            st.values(sorted.data() + b, e - b, vals.data() + b * size_t(ch), inside.data() + b);
        }
        EXPECT_GT(direct, pts.size() / 10) << "the direct path was exercised";
        EXPECT_EQ(attr.field().extractedElementCount(), 0u);
        for (size_t i = 0; i < sorted.size(); ++i) {
            ASSERT_TRUE(inside[i]);
            const Vec3d& p = sorted[i];
            double num[3] = {0, 0, 0}, den = 0.0;
            for (size_t a = 0; a < lat.anchorCount(); ++a) {
                const auto& an = lat.anchors()[a];
                double b = 1.0;
                for (int ax = 0; ax < 3 && b != 0.0; ++ax) {
                    math::KnotVector t;
                    for (int k = 0; k < 5; ++k) t[size_t(k)] = double(an.knots[ax][size_t(k)]);
                    b *= math::evalCubicBasis(t, p[ax]).value;
                }
                den += b;
                for (int c = 0; c < ch; ++c) num[c] += b * cv[a * size_t(ch) + size_t(c)];
            }
            EvalResult r;
            ASSERT_TRUE(attr.field().eval(p, 0, r));
            for (int c = 0; c < ch; ++c) {
                const double v = vals[i * size_t(ch) + size_t(c)];
                ASSERT_NEAR(v, num[c] / den, 1e-12) << "point " << p << " channel " << c;
                ASSERT_NEAR(v, r.value[c], 1e-12) << "point " << p << " channel " << c;
            }
        }
        EXPECT_GT(attr.field().rationalElementCount(), 0u) << "rational elements were evaluated";
    }
}

TEST(TestTSplineVolume, CursorEvaluationIsBitIdenticalAlongRays)
{
    // Rays of closely spaced points (consecutive points mostly in the same element) with
    // points exactly on cell faces and element breaks, through a T-lattice with cut cells:
    // evaluation through a cursor gives the bits of plain evaluation, eager and lazy.
    std::mt19937_64 rng(17);
    TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 1), 40);
    lat.build();
    std::vector<double> cv(lat.anchorCount());
    std::uniform_real_distribution<double> uni(-1, 1);
    for (double& v : cv) v = uni(rng);
    const lattice::IntBox dom = lat.domain();
    std::vector<Vec3d> pts;
    for (int r = 0; r < 60; ++r) {
        Vec3d p = randomPoint(rng, dom), d = randomPoint(rng, dom) - p;
        if (r % 3 == 0) d = Vec3d(r % 2 ? 1 : 0, 0, r % 2 ? 0 : 1); // along an axis: hits faces exactly
        if (r % 3 == 0) p = Vec3d(std::floor(p[0]), std::floor(p[1]), 0.0);
        for (double t = 0; t <= 1.0; t += 1.0 / 128) pts.push_back(r % 3 == 0 ? p + d * (16.0 * t) : p + d * t);
    }
    for (int c = 0; c < 64; ++c) pts.push_back(Vec3d(dom.hi[0], dom.hi[1], c * 0.125)); // upper domain faces
    size_t cached = 0;
    for (Precision prec : {Precision::Float64, Precision::Float32})
        for (model::Extraction ex : {model::Extraction::Eager, model::Extraction::Lazy}) {
            const Attribute a("a", AttributeType::Float, lat, {0}, cv, prec, true, ex);
            model::BezierField::Cursor cur;
            for (size_t i = 0; i < pts.size(); ++i)
                for (int order = 0; order <= 2; ++order) {
                    EvalResult plain, viaCursor;
                    const bool in = a.field().eval(pts[i], order, plain);
                    const bool hit = cur.coeffs && pts[i][0] >= cur.lo[0] && pts[i][0] < cur.hi[0] &&
                                     pts[i][1] >= cur.lo[1] && pts[i][1] < cur.hi[1] && pts[i][2] >= cur.lo[2] &&
                                     pts[i][2] < cur.hi[2];
                    cached += hit ? 1 : 0;
                    ASSERT_EQ(a.field().eval(pts[i], order, viaCursor, cur), in) << "point " << i;
                    ASSERT_EQ(std::memcmp(&plain, &viaCursor, sizeof(EvalResult)), 0) << "point " << i;
                }
            EvalResult out;
            EXPECT_FALSE(a.field().eval(Vec3d(-1, 0, 0), 0, out, cur)) << "outside the domain";
        }
    EXPECT_GT(cached, pts.size()) << "the cursor must be used";
}
