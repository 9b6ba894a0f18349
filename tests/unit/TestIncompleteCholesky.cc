// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/IncompleteCholesky.h>

#include <Eigen/IterativeLinearSolvers>
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

using tsvdb::fit::SparseLower;

namespace {

/// Lower triangle of a random sparse symmetric matrix: a 3-D 7^3-stencil grid operator with
/// random couplings, some dropped (so the factorisation meets fill-in it must select from),
/// plus @a diagonal on the diagonal.
SparseLower randomLower(int nx, double keep, double diagonal, unsigned seed)
{
    std::mt19937_64 rng(seed);
    std::uniform_real_distribution<double> uni(-1.0, 1.0), coin(0.0, 1.0);
    const int n = nx * nx * nx;
    std::vector<Eigen::Triplet<double, int32_t>> t;
    auto id = [nx](int x, int y, int z) { return (x * nx + y) * nx + z; };
    for (int x = 0; x < nx; ++x)
        for (int y = 0; y < nx; ++y)
            for (int z = 0; z < nx; ++z) {
                const int i = id(x, y, z);
                t.emplace_back(i, i, diagonal + coin(rng));
                for (int dx = -3; dx <= 0; ++dx)
                    for (int dy = -3; dy <= 3; ++dy)
                        for (int dz = -3; dz <= 3; ++dz) {
                            const int X = x + dx, Y = y + dy, Z = z + dz;
                            if (X < 0 || Y < 0 || Z < 0 || Y >= nx || Z >= nx) continue;
                            const int j = id(X, Y, Z);
                            if (j >= i || coin(rng) > keep) continue;
                            t.emplace_back(i, j, 0.3 * uni(rng)); // (row i, column j), i > j
                        }
            }
    SparseLower L(n, n);
    L.setFromTriplets(t.begin(), t.end());
    L.makeCompressed(); // column-major, rows ascending: the diagonal first in each column
    return L;
}

/// @a reload: through the raw-array entry point, restarts refilling the input by callback
/// instead of from the copy kept inside.
void expectSameAsEigen(const SparseLower& A, bool reload = false)
{
    Eigen::IncompleteCholesky<double, Eigen::Lower, Eigen::NaturalOrdering<int32_t>> ref(A);
    SparseLower L = A;
    Eigen::VectorXd scale;
    int reloads = 0;
    const bool ok = reload ? tsvdb::fit::incompleteCholesky(
                                 int32_t(L.cols()), L.outerIndexPtr(), L.innerIndexPtr(), L.valuePtr(), scale, 1e-3,
                                 [&](int32_t m) { // columns 0..m-1 only
                                     ++reloads;
                                     const int32_t e = A.outerIndexPtr()[m];
                                     std::copy(A.innerIndexPtr(), A.innerIndexPtr() + e, L.innerIndexPtr());
                                     std::copy(A.valuePtr(), A.valuePtr() + e, L.valuePtr());
                                 })
                           : tsvdb::fit::incompleteCholesky(L, scale);
    if (reload && A.rows() == 512) EXPECT_GT(reloads, 0); // the indefinite case restarts
    ASSERT_EQ(ok, ref.info() == Eigen::Success);
    const SparseLower& R = ref.matrixL();
    ASSERT_EQ(L.nonZeros(), R.nonZeros());
    for (Eigen::Index j = 0; j <= L.cols(); ++j) ASSERT_EQ(L.outerIndexPtr()[j], R.outerIndexPtr()[j]);
    for (Eigen::Index k = 0; k < L.nonZeros(); ++k) {
        ASSERT_EQ(L.innerIndexPtr()[k], R.innerIndexPtr()[k]) << k;
        ASSERT_EQ(L.valuePtr()[k], R.valuePtr()[k]) << k; // bit for bit
    }
    for (Eigen::Index j = 0; j < L.cols(); ++j) ASSERT_EQ(scale[j], ref.scalingS()[j]);
}

} // namespace

TEST(TestIncompleteCholesky, SameFactorAsEigen)
{
    // Diagonally dominant (no shift), weaker diagonals (pivots shrink; fill-in selection), and
    // indefinite (Eigen's shifted restarts).
    expectSameAsEigen(randomLower(9, 0.5, 40.0, 1));
    expectSameAsEigen(randomLower(9, 0.3, 6.0, 2));
    expectSameAsEigen(randomLower(8, 0.4, -2.0, 3));
    expectSameAsEigen(randomLower(9, 0.3, 6.0, 2), true);
    expectSameAsEigen(randomLower(8, 0.4, -2.0, 3), true);
}

TEST(TestIncompleteCholesky, ExactOnABandedMatrix)
{
    // Without fill outside the band (a tridiagonal matrix), the incomplete factor is the exact
    // Cholesky factor of the scaled matrix: S^-1 L L^T S^-1 reproduces A.
    const int n = 200;
    std::vector<Eigen::Triplet<double, int32_t>> t;
    for (int i = 0; i < n; ++i) {
        t.emplace_back(i, i, 4.0 + 0.01 * i);
        if (i + 1 < n) t.emplace_back(i + 1, i, -1.0 - 0.002 * i);
    }
    SparseLower A(n, n);
    A.setFromTriplets(t.begin(), t.end());
    A.makeCompressed();
    SparseLower L = A;
    Eigen::VectorXd s;
    ASSERT_TRUE(tsvdb::fit::incompleteCholesky(L, s));
    const Eigen::MatrixXd Ld(L), Ad(A);
    const Eigen::MatrixXd Si = s.cwiseInverse().asDiagonal();
    const Eigen::MatrixXd full = Ad.selfadjointView<Eigen::Lower>();
    EXPECT_LT((Si * Ld * Ld.transpose() * Si - full).cwiseAbs().maxCoeff(), 1e-12);
}

TEST(TestIncompleteCholesky, WithoutFillItIsTheDenseICZero)
{
    // Fill::None against a dense IC(0) written out here: on the scaled matrix S A S (S from the
    // factorisation, so the reference sees the same input), right-looking elimination whose
    // updates are applied only inside the lower pattern of A. Diagonally dominant (no shift)
    // and weaker diagonals (pivots shrink); the factor keeps A's pattern exactly.
    for (const auto& [nx, keep, diag, seed] : {std::tuple<int, double, double, unsigned>{7, 0.5, 40.0, 1},
                                               std::tuple<int, double, double, unsigned>{7, 0.3, 6.0, 2},
                                               std::tuple<int, double, double, unsigned>{6, 0.4, 3.0, 5}}) {
        const SparseLower A = randomLower(nx, keep, diag, seed);
        SparseLower L = A;
        Eigen::VectorXd scale;
        ASSERT_TRUE(tsvdb::fit::incompleteCholesky(int32_t(L.cols()), L.outerIndexPtr(), L.innerIndexPtr(), L.valuePtr(),
                                                   scale, 1e-3, {}, tsvdb::fit::Fill::None));
        const int n = int(A.rows());
        Eigen::MatrixXd M = Eigen::MatrixXd::Zero(n, n);
        Eigen::MatrixXi in = Eigen::MatrixXi::Zero(n, n);
        for (int j = 0; j < n; ++j)
            for (SparseLower::InnerIterator it(A, j); it; ++it) {
                M(it.row(), j) = scale[it.row()] * it.value() * scale[j];
                in(it.row(), j) = 1;
            }
        for (int k = 0; k < n; ++k) {
            ASSERT_GT(M(k, k), 0.0) << "the reference breaks down: the case needs a shift";
            M(k, k) = std::sqrt(M(k, k));
            for (int i = k + 1; i < n; ++i)
                if (in(i, k)) M(i, k) /= M(k, k);
            for (int j = k + 1; j < n; ++j) {
                if (!in(j, k)) continue;
                for (int i = j; i < n; ++i)
                    if (in(i, j) && in(i, k)) M(i, j) -= M(i, k) * M(j, k);
            }
        }
        ASSERT_EQ(L.nonZeros(), A.nonZeros());
        size_t count = 0;
        for (int j = 0; j < n; ++j)
            for (SparseLower::InnerIterator it(L, j); it; ++it) {
                ASSERT_EQ(in(it.row(), j), 1) << "fill-in at (" << it.row() << ", " << j << ")";
                ASSERT_NEAR(it.value(), M(it.row(), j), 1e-12 * std::max(1.0, std::abs(M(it.row(), j))));
                ++count;
            }
        EXPECT_EQ(count, size_t(A.nonZeros()));
    }
}
