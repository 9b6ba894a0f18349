// SPDX-License-Identifier: Apache-2.0
// The normal equations from separable 1-D terms (fit/SeparableTerms.h) against plain
// references: 1-D moments by Gauss quadrature on unit intervals, and whole solves against a
// dense system built sample by sample from the rational basis, with the thin-plate integral
// taken by 3-D Gauss quadrature over every voxel.
#include "TestUtil.h"

#include <tsvdb/fit/Fitter.h>
#include <tsvdb/fit/SeparableTerms.h>
#include <tsvdb/math/BSpline.h>

#include <Eigen/Dense>
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

using namespace tsvdb;
using namespace tsvdb::test;
using tsvdb::fit::detail::SeparableTerms;

namespace {

// Gauss-Legendre on [-1, 1], 4 points (exact to degree 7): integer knots make every product
// of two cubic B-splines (or of their derivatives) one polynomial per unit interval.
const double kX[4] = {-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526};
const double kW[4] = {0.3478548451374538, 0.6521451548625461, 0.6521451548625461, 0.3478548451374538};

math::BasisValue basis(const lattice::IntKnots& k, double u) { return math::evalCubicBasis(lattice::toDouble(k), u); }

} // namespace

TEST(TestSeparableTerms, MomentsMatchQuadratureOnUnitIntervals)
{
    std::mt19937_64 rng(3);
    std::uniform_int_distribution<int> gap(0, 3), start(-6, 6);
    const int32_t lo = -4, hi = 9;
    int checked = 0;
    for (int t = 0; t < 400; ++t) {
        lattice::IntKnots f, g;
        f[0] = start(rng);
        g[0] = start(rng);
        for (int i = 1; i < 5; ++i) {
            f[size_t(i)] = f[size_t(i - 1)] + gap(rng);
            g[size_t(i)] = g[size_t(i - 1)] + gap(rng);
        }
        if (f[4] == f[0] || g[4] == g[0]) continue;
        // Clamp to the domain as the lattice does at its faces (repeated knots there).
        for (auto* k : {&f, &g})
            for (auto& v : *k) v = std::clamp(v, lo, hi);
        if (f[4] == f[0] || g[4] == g[0]) continue;
        double m0 = 0, m1 = 0, m2 = 0, s = 0;
        for (int x = lo; x < hi; ++x)
            for (int q = 0; q < 4; ++q) {
                const double u = x + 0.5 + 0.5 * kX[q], w = 0.5 * kW[q];
                const math::BasisValue a = basis(f, u), b = basis(g, u);
                m0 += w * a.value * b.value;
                m1 += w * a.d1 * b.d1;
                m2 += w * a.d2 * b.d2;
            }
        // Sample positions as elements take them: each lo..hi-1, and the domain's upper face
        // (as a left limit there). Positions outside either support add nothing.
        for (int x = lo; x <= hi; ++x) {
            auto value = [&](const lattice::IntKnots& k) {
                if (x < k[0] || x > k[4] || (x == k[4] && x != hi)) return 0.0;
                // The piece of the span that holds x (the last one at the upper face).
                int span = 0;
                while (span < 3 && !(x >= k[size_t(span)] && x < k[size_t(span + 1)])) ++span;
                if (x == hi || !(x >= k[size_t(span)] && x < k[size_t(span + 1)]))
                    for (span = 3; span > 0 && k[size_t(span)] == k[size_t(span + 1)]; --span) {}
                const double e0 = k[size_t(span)], e1 = k[size_t(span + 1)];
                const auto c = math::cubicPieceBernstein(lattice::toDouble(k), e0, e1);
                const double t = (x - e0) / (e1 - e0);
                const double mt = 1 - t;
                return c[0] * mt * mt * mt + 3 * c[1] * t * mt * mt + 3 * c[2] * t * t * mt + c[3] * t * t * t;
            };
            s += value(f) * value(g);
        }
        const SeparableTerms::Moments m = SeparableTerms::moments(f, g, lo, hi);
        const double scale = 1.0 + std::abs(m2);
        EXPECT_NEAR(m.m0, m0, 1e-12) << t;
        EXPECT_NEAR(m.m1, m1, 1e-12 * scale) << t;
        EXPECT_NEAR(m.m2, m2, 1e-11 * scale) << t;
        EXPECT_NEAR(m.s, s, 1e-12) << t;
        ++checked;
    }
    EXPECT_GT(checked, 200);
}

TEST(TestSeparableTerms, GlobalAndLocalSolvesMatchADenseSystemBuiltSampleBySample)
{
    // Random T-lattices (T-junctions, hence normalised bases) over 16^3 voxels, data in some
    // 8^3 leaves only (positions without samples), thin-plate smoothing on.
    for (unsigned seed : {1u, 2u}) {
        std::mt19937_64 rng(seed);
        TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 2, 2), 12, 2);
        lat.build();
        const lattice::IntBox dom = lat.domain();
        openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
        std::vector<uint8_t> leafOn(8);
        for (int l = 0; l < 8; ++l) leafOn[size_t(l)] = (seed + unsigned(l)) % 3 != 0;
        {
            auto acc = g->getAccessor();
            for (int i = 0; i < 16; ++i)
                for (int j = 0; j < 16; ++j)
                    for (int k = 0; k < 16; ++k)
                        if (leafOn[size_t((i / 8) + 2 * (j / 8) + 4 * (k / 8))])
                            acc.setValue(openvdb::Coord(i, j, k),
                                         float(0.4 + 0.3 * std::sin(0.5 * i + 0.2 * j) * std::cos(0.3 * k) +
                                               ((i - 7) * (i - 7) + (j - 8) * (j - 8) < 20 ? 0.3 : 0.0)));
        }
        auto src = fit::makeGridSource(g);
        const size_t n = lat.anchorCount();
        const double sigma = 1e-3;
        auto B = [&](size_t a, const openvdb::Vec3d& p, int d0, int d1, int d2) {
            const int d[3] = {d0, d1, d2};
            double v = 1.0;
            for (int ax = 0; ax < 3; ++ax) {
                const math::BasisValue b = basis(lat.anchors()[a].knots[size_t(ax)], p[ax]);
                v *= d[ax] == 0 ? b.value : d[ax] == 1 ? b.d1 : b.d2;
            }
            return v;
        };
        Eigen::MatrixXd A = Eigen::MatrixXd::Zero(Eigen::Index(n), Eigen::Index(n));
        Eigen::VectorXd rhs = Eigen::VectorXd::Zero(Eigen::Index(n));
        // Data term: every sample (every position of the domain that a source voxel covers).
        auto cur = src->cursor();
        std::vector<double> phi(n);
        int samples = 0;
        for (int k = dom.lo[2]; k <= dom.hi[2]; ++k)
            for (int j = dom.lo[1]; j <= dom.hi[1]; ++j)
                for (int i = dom.lo[0]; i <= dom.hi[0]; ++i) {
                    double q;
                    if (!cur->at(Coord(i, j, k), &q)) continue;
                    ++samples;
                    const openvdb::Vec3d p(i, j, k);
                    double w = 0.0;
                    for (size_t a = 0; a < n; ++a) w += (phi[a] = B(a, p, 0, 0, 0));
                    std::vector<size_t> nz;
                    for (size_t a = 0; a < n; ++a)
                        if (phi[a] != 0.0) nz.push_back(a);
                    for (size_t a : nz) {
                        rhs[Eigen::Index(a)] += phi[a] / w * q;
                        for (size_t b : nz) A(Eigen::Index(a), Eigen::Index(b)) += phi[a] * phi[b] / (w * w);
                    }
                }
        ASSERT_GT(samples, 0);
        ASSERT_LT(samples, 17 * 17 * 17);
        // Thin-plate term of the numerator, by 4^3-point Gauss quadrature in every voxel.
        const int dd[6][3] = {{2, 0, 0}, {0, 2, 0}, {0, 0, 2}, {1, 1, 0}, {1, 0, 1}, {0, 1, 1}};
        const double dw[6] = {1, 1, 1, 2, 2, 2};
        std::vector<std::array<double, 6>> der(n);
        std::vector<size_t> live;
        for (int k = dom.lo[2]; k < dom.hi[2]; ++k)
            for (int j = dom.lo[1]; j < dom.hi[1]; ++j)
                for (int i = dom.lo[0]; i < dom.hi[0]; ++i) {
                    // The anchors whose support holds this voxel.
                    live.clear();
                    const int v[3] = {i, j, k};
                    for (size_t a = 0; a < n; ++a) {
                        const lattice::IntBox& sa = lat.support(a);
                        bool in = true;
                        for (int ax = 0; ax < 3; ++ax) in = in && sa.lo[ax] <= v[ax] && v[ax] + 1 <= sa.hi[ax];
                        if (in) live.push_back(a);
                    }
                    for (int qz = 0; qz < 4; ++qz)
                        for (int qy = 0; qy < 4; ++qy)
                            for (int qx = 0; qx < 4; ++qx) {
                                const openvdb::Vec3d p(i + 0.5 + 0.5 * kX[qx], j + 0.5 + 0.5 * kX[qy], k + 0.5 + 0.5 * kX[qz]);
                                const double w = 0.125 * kW[qx] * kW[qy] * kW[qz];
                                for (size_t a : live) {
                                    math::BasisValue b[3];
                                    for (int ax = 0; ax < 3; ++ax) b[ax] = basis(lat.anchors()[a].knots[size_t(ax)], p[ax]);
                                    for (int t = 0; t < 6; ++t) {
                                        double v = 1.0;
                                        for (int ax = 0; ax < 3; ++ax) {
                                            const int o = dd[t][ax];
                                            v *= o == 0 ? b[ax].value : o == 1 ? b[ax].d1 : b[ax].d2;
                                        }
                                        der[a][size_t(t)] = v;
                                    }
                                }
                                for (size_t ia = 0; ia < live.size(); ++ia)
                                    for (size_t ib = 0; ib <= ia; ++ib) {
                                        const size_t a = live[ia], b = live[ib];
                                        double s2 = 0.0;
                                        for (int t = 0; t < 6; ++t) s2 += dw[t] * der[a][size_t(t)] * der[b][size_t(t)];
                                        A(Eigen::Index(a), Eigen::Index(b)) += sigma * w * s2;
                                        if (a != b) A(Eigen::Index(b), Eigen::Index(a)) += sigma * w * s2;
                                    }
                            }
                }
        const Eigen::VectorXd ref = A.ldlt().solve(rhs);
        fit::FitOptions opts;
        opts.solverTolerance = 1e-13; // a double matrix, solved to rounding
        const std::vector<double> x = fit::solveOnLattice(lat, *src, sigma, nullptr, opts);
        ASSERT_EQ(x.size(), n);
        double worst = 0.0;
        for (size_t a = 0; a < n; ++a) worst = std::max(worst, std::abs(x[a] - ref[Eigen::Index(a)]));
        EXPECT_LT(worst, 1e-7) << "seed " << seed << ", " << n << " anchors, " << samples << " samples";

        // A local solve: the anchors of the lower x half free, the others held at perturbed
        // values; the reference solves the free block with the held couplings moved right.
        std::vector<uint32_t> freeAnchors;
        std::vector<double> held(n);
        for (size_t a = 0; a < n; ++a) {
            held[a] = ref[Eigen::Index(a)] + 0.05 * std::sin(double(a));
            if (lat.anchors()[a].position[0] < 8) freeAnchors.push_back(uint32_t(a));
        }
        const Eigen::Index nf = Eigen::Index(freeAnchors.size());
        ASSERT_GT(nf, 0);
        ASSERT_LT(size_t(nf), n);
        std::vector<uint8_t> isFree(n, 0);
        for (uint32_t a : freeAnchors) isFree[a] = 1;
        Eigen::MatrixXd Aff(nf, nf);
        Eigen::VectorXd bf(nf);
        for (Eigen::Index i = 0; i < nf; ++i) {
            const Eigen::Index a = Eigen::Index(freeAnchors[size_t(i)]);
            bf[i] = rhs[a];
            for (size_t h = 0; h < n; ++h)
                if (!isFree[h]) bf[i] -= A(a, Eigen::Index(h)) * held[h];
            for (Eigen::Index j = 0; j < nf; ++j) Aff(i, j) = A(a, Eigen::Index(freeAnchors[size_t(j)]));
        }
        const Eigen::VectorXd localRef = Aff.ldlt().solve(bf);
        const std::vector<double> y = fit::solveLocally(lat, *src, sigma, held, freeAnchors, opts);
        double worstLocal = 0.0, worstHeld = 0.0;
        for (Eigen::Index i = 0; i < nf; ++i)
            worstLocal = std::max(worstLocal, std::abs(y[freeAnchors[size_t(i)]] - localRef[i]));
        for (size_t h = 0; h < n; ++h)
            if (!isFree[h]) worstHeld = std::max(worstHeld, std::abs(y[h] - held[h]));
        EXPECT_LT(worstLocal, 1e-7) << "seed " << seed << ", " << nf << " free anchors";
        EXPECT_EQ(worstHeld, 0.0);
    }
}
