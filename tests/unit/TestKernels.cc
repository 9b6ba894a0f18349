// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/Kernels.h>

#include <Eigen/Sparse>
#include <gtest/gtest.h>

#include <random>
#include <vector>

namespace {

namespace kernels = tsvdb::fit::kernels;

/// A random sparse symmetric matrix: its lower triangle by rows (columns ascending, the
/// diagonal last), as the solver stores it, and the same matrix in full for Eigen.
struct RandomSymmetric {
    int32_t n = 0;
    std::vector<int32_t> outer, inner;
    std::vector<double> values;
    Eigen::SparseMatrix<double> full;
};

RandomSymmetric randomSymmetric(int32_t n, int band, double keep, unsigned seed)
{
    std::mt19937_64 rng(seed);
    std::uniform_real_distribution<double> uni(-1.0, 1.0), coin(0.0, 1.0);
    RandomSymmetric m;
    m.n = n;
    m.outer.push_back(0);
    std::vector<Eigen::Triplet<double>> t;
    for (int32_t r = 0; r < n; ++r) {
        for (int32_t c = std::max(0, r - band); c < r; ++c) {
            if (coin(rng) > keep) continue;
            const double v = uni(rng);
            m.inner.push_back(c);
            m.values.push_back(v);
            t.emplace_back(r, c, v);
            t.emplace_back(c, r, v);
        }
        const double d = 2.0 * band + coin(rng); // diagonally dominant
        m.inner.push_back(r);
        m.values.push_back(d);
        t.emplace_back(r, r, d);
        m.outer.push_back(int32_t(m.inner.size()));
    }
    m.full.resize(n, n);
    m.full.setFromTriplets(t.begin(), t.end());
    return m;
}

/// x in the kernels' layout: channels 0-2 of a stride of 4, lane 3 zero.
std::vector<double> interleave(const Eigen::MatrixXd& X)
{
    std::vector<double> x(size_t(X.rows()) * 4, 0.0);
    for (Eigen::Index r = 0; r < X.rows(); ++r)
        for (int c = 0; c < 3; ++c) x[size_t(r) * 4 + size_t(c)] = X(r, c);
    return x;
}

} // namespace

TEST(TestKernels, SymmetricProductMatchesEigenAndTheScalarLoopBitForBit)
{
    if (!kernels::haveAvx()) GTEST_SKIP() << "no AVX on this CPU: the solver uses its scalar loops";
    const RandomSymmetric m = randomSymmetric(3000, 60, 0.3, 7);
    std::mt19937_64 rng(11);
    std::uniform_real_distribution<double> uni(-1.0, 1.0);
    Eigen::MatrixXd X(m.n, 3);
    for (Eigen::Index i = 0; i < X.size(); ++i) X.data()[i] = uni(rng);
    const std::vector<double> x = interleave(X);
    std::vector<float> valuesF(m.values.begin(), m.values.end());
    for (int single = 0; single < 2; ++single) {
        std::vector<double> y(x.size(), 0.0);
        // Two row ranges, as the solver's row blocks call it.
        for (const auto& range : {std::make_pair(0, 1700), std::make_pair(1700, 3000)}) {
            if (single)
                kernels::symmetricRows4(m.outer.data(), m.inner.data(), valuesF.data(), size_t(range.first),
                                        size_t(range.second), x.data(), y.data());
            else
                kernels::symmetricRows4(m.outer.data(), m.inner.data(), m.values.data(), size_t(range.first),
                                        size_t(range.second), x.data(), y.data());
        }
        // The independent reference: Eigen's product with the full matrix (float entries
        // rounded as the kernel reads them).
        Eigen::SparseMatrix<double> A = m.full;
        if (single)
            for (int k = 0; k < A.outerSize(); ++k)
                for (Eigen::SparseMatrix<double>::InnerIterator it(A, k); it; ++it)
                    it.valueRef() = double(float(it.value()));
        const Eigen::MatrixXd ref = A * X;
        // The scalar loop the solver runs without AVX: row r adds a_rc x_c to its sum and
        // a_rc x_r to y_c, then the diagonal, then adds its sum to y_r.
        std::vector<double> ys(x.size(), 0.0);
        for (int32_t r = 0; r < m.n; ++r) {
            double acc[3] = {0.0, 0.0, 0.0};
            const int32_t last = m.outer[size_t(r) + 1] - 1;
            for (int32_t k = m.outer[size_t(r)]; k < last; ++k) {
                const double v = single ? double(valuesF[size_t(k)]) : m.values[size_t(k)];
                const size_t c = size_t(m.inner[size_t(k)]);
                for (int j = 0; j < 3; ++j) {
                    acc[j] += v * x[c * 4 + size_t(j)];
                    ys[c * 4 + size_t(j)] += v * x[size_t(r) * 4 + size_t(j)];
                }
            }
            const double v = single ? double(valuesF[size_t(last)]) : m.values[size_t(last)];
            for (int j = 0; j < 3; ++j) acc[j] += v * x[size_t(r) * 4 + size_t(j)];
            for (int j = 0; j < 3; ++j) ys[size_t(r) * 4 + size_t(j)] += acc[j];
        }
        double worst = 0.0;
        for (int32_t r = 0; r < m.n; ++r) {
            for (int j = 0; j < 3; ++j) {
                worst = std::max(worst, std::abs(y[size_t(r) * 4 + size_t(j)] - ref(r, j)) / (1.0 + std::abs(ref(r, j))));
                ASSERT_EQ(y[size_t(r) * 4 + size_t(j)], ys[size_t(r) * 4 + size_t(j)]) << "row " << r << " channel " << j;
            }
            ASSERT_EQ(y[size_t(r) * 4 + 3], 0.0) << "padding lane written, row " << r;
        }
        EXPECT_LT(worst, 1e-13) << (single ? "float" : "double") << " entries";
    }
}

TEST(TestKernels, TriangularSweepsSolveTheFactorSystems)
{
    if (!kernels::haveAvx()) GTEST_SKIP() << "no AVX on this CPU: the solver uses its scalar loops";
    // A random lower-triangular factor by compressed columns, the diagonal first in each.
    const int32_t n = 2500;
    std::mt19937_64 rng(5);
    std::uniform_real_distribution<double> uni(-1.0, 1.0), coin(0.0, 1.0);
    std::vector<int32_t> outer{0}, inner;
    std::vector<double> values;
    std::vector<Eigen::Triplet<double>> t;
    for (int32_t c = 0; c < n; ++c) {
        const double d = 1.5 + coin(rng);
        inner.push_back(c);
        values.push_back(d);
        t.emplace_back(c, c, d);
        for (int32_t r = c + 1; r < std::min(n, c + 80); ++r) {
            if (coin(rng) > 0.1) continue;
            const double v = 0.2 * uni(rng);
            inner.push_back(r);
            values.push_back(v);
            t.emplace_back(r, c, v);
        }
        outer.push_back(int32_t(inner.size()));
    }
    Eigen::SparseMatrix<double> L(n, n);
    L.setFromTriplets(t.begin(), t.end());
    Eigen::MatrixXd Bm(n, 3);
    for (Eigen::Index i = 0; i < Bm.size(); ++i) Bm.data()[i] = uni(rng);
    std::vector<float> valuesF(values.begin(), values.end());
    for (int single = 0; single < 2; ++single) {
        std::vector<double> v = interleave(Bm);
        if (single) kernels::triangularSweeps4(n, outer.data(), inner.data(), valuesF.data(), v.data());
        else kernels::triangularSweeps4(n, outer.data(), inner.data(), values.data(), v.data());
        Eigen::SparseMatrix<double> Lr = L;
        if (single)
            for (int k = 0; k < Lr.outerSize(); ++k)
                for (Eigen::SparseMatrix<double>::InnerIterator it(Lr, k); it; ++it)
                    it.valueRef() = double(float(it.value()));
        // Independent reference: Eigen's triangular solves, L y = b, then L^T z = y.
        const Eigen::MatrixXd y = Lr.triangularView<Eigen::Lower>().solve(Bm);
        const Eigen::MatrixXd z = Lr.transpose().triangularView<Eigen::Upper>().solve(y);
        double worst = 0.0;
        for (int32_t r = 0; r < n; ++r) {
            for (int j = 0; j < 3; ++j)
                worst = std::max(worst, std::abs(v[size_t(r) * 4 + size_t(j)] - z(r, j)) / (1.0 + std::abs(z(r, j))));
            ASSERT_EQ(v[size_t(r) * 4 + 3], 0.0) << "padding lane written, row " << r;
        }
        EXPECT_LT(worst, 1e-12) << (single ? "float" : "double") << " factor";
    }
}
