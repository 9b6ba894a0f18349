// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/math/BSpline.h>

#include <gtest/gtest.h>

#include <cmath>
#include <random>

using namespace tsvdb::math;

namespace {
// Closed form of the uniform cubic B-spline on knots 0,1,2,3,4 and its derivatives.
void uniformClosedForm(double u, double& v, double& d1, double& d2)
{
    v = d1 = d2 = 0.0;
    if (u < 0 || u >= 4) return;
    if (u < 1) { v = u * u * u / 6; d1 = u * u / 2; d2 = u; }
    else if (u < 2) {
        const double s = u - 1;
        v = (-3 * s * s * s + 3 * s * s + 3 * s + 1) / 6;
        d1 = (-9 * s * s + 6 * s + 3) / 6;
        d2 = (-18 * s + 6) / 6;
    } else if (u < 3) {
        const double s = u - 2;
        v = (3 * s * s * s - 6 * s * s + 4) / 6;
        d1 = (9 * s * s - 12 * s) / 6;
        d2 = (18 * s - 12) / 6;
    } else {
        const double s = 4 - u;
        v = s * s * s / 6; d1 = -s * s / 2; d2 = s;
    }
}

double bernsteinSum(const std::array<double, 4>& b, double s)
{
    double bb[4];
    bernstein3(s, bb, nullptr, nullptr);
    return b[0] * bb[0] + b[1] * bb[1] + b[2] * bb[2] + b[3] * bb[3];
}
} // namespace

TEST(TestBSpline, UniformMatchesClosedForm)
{
    const KnotVector t{0, 1, 2, 3, 4};
    for (int i = 0; i <= 400; ++i) {
        const double u = -0.5 + 5.0 * i / 400.0;
        double v, d1, d2;
        uniformClosedForm(u, v, d1, d2);
        const BasisValue b = evalCubicBasis(t, u);
        EXPECT_NEAR(b.value, v, 1e-14) << u;
        if (u != 4.0) { // the closed form is right-open; the basis takes the left limit at t4
            EXPECT_NEAR(b.d1, d1, 1e-13) << u;
            EXPECT_NEAR(b.d2, d2, 1e-12) << u;
        }
    }
}

TEST(TestBSpline, ClampedEndFunctions)
{
    // [0,0,0,0,1] is (1-u)^3 on [0,1]; [0,1,1,1,1] is u^3 with the closed right end.
    for (int i = 0; i <= 100; ++i) {
        const double u = i / 100.0;
        EXPECT_NEAR(evalCubicBasis({0, 0, 0, 0, 1}, u).value, std::pow(1 - u, 3), 1e-15);
        EXPECT_NEAR(evalCubicBasis({0, 0, 0, 0, 1}, u).d1, -3 * std::pow(1 - u, 2), 1e-14);
        EXPECT_NEAR(evalCubicBasis({0, 1, 1, 1, 1}, u).value, u * u * u, 1e-15);
        EXPECT_NEAR(evalCubicBasis({0, 1, 1, 1, 1}, u).d2, 6 * u, 1e-13);
    }
    EXPECT_EQ(evalCubicBasis({0, 1, 1, 1, 1}, 1.0).value, 1.0);
    EXPECT_EQ(evalCubicBasis({0, 0, 0, 0, 1}, 0.0).value, 1.0);
}

TEST(TestBSpline, PieceBernsteinMatchesPointEvaluation)
{
    std::mt19937_64 rng(7);
    std::uniform_real_distribution<double> uni(0, 1);
    for (int trial = 0; trial < 500; ++trial) {
        // Random knot vector, with occasional repeated ends as at a clamped boundary.
        KnotVector t;
        double x = 0;
        for (int i = 0; i < 5; ++i) {
            t[i] = x;
            if (i < 4 && !(trial % 5 == 0 && i < 2)) x += 0.25 + 4 * uni(rng);
        }
        for (int span = 0; span < 4; ++span) {
            if (t[span] == t[span + 1]) continue;
            // A sub-interval of the span, as produced by finer elements.
            const double a = t[span] + (t[span + 1] - t[span]) * 0.3 * uni(rng);
            const double b = t[span + 1] - (t[span + 1] - a) * 0.3 * uni(rng);
            const auto bern = cubicPieceBernstein(t, a, b);
            for (int k = 0; k <= 10; ++k) {
                const double s = k / 10.0;
                const double u = a + s * (b - a);
                EXPECT_NEAR(bernsteinSum(bern, s), evalCubicBasis(t, u).value, 1e-13);
            }
        }
        // Outside the support everything vanishes.
        const auto out = cubicPieceBernstein(t, t[4] + 1, t[4] + 2);
        for (double c : out) EXPECT_EQ(c, 0.0);
    }
}

TEST(TestBSpline, BernsteinDerivativesMatchFiniteDifferences)
{
    for (int k = 1; k < 20; ++k) {
        const double s = k / 20.0, h = 1e-6;
        double b[4], db[4], ddb[4], bp[4], bm[4], dp[4], dm[4];
        bernstein3(s, b, db, ddb);
        bernstein3(s + h, bp, dp, nullptr);
        bernstein3(s - h, bm, dm, nullptr);
        double sum = 0;
        for (int i = 0; i < 4; ++i) {
            sum += b[i];
            EXPECT_NEAR(db[i], (bp[i] - bm[i]) / (2 * h), 1e-8);
            EXPECT_NEAR(ddb[i], (dp[i] - dm[i]) / (2 * h), 1e-7);
        }
        EXPECT_NEAR(sum, 1.0, 1e-15);
    }
}
