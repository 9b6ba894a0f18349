// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/IncompleteCholesky.h>

#include <tsvdb/Exception.h>

#include <Eigen/Dense>
#include <tbb/task_arena.h>
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

using tsvdb::fit::SparseLower;

namespace {

/// Lower triangle of a random sparse symmetric matrix: a 3-D grid operator with random
/// couplings within @a radius on each axis, some dropped, plus @a diagonal on the diagonal.
SparseLower randomLower(int nx, double keep, double diagonal, unsigned seed, int radius = 3)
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
                for (int dx = -radius; dx <= 0; ++dx)
                    for (int dy = -radius; dy <= radius; ++dy)
                        for (int dz = -radius; dz <= radius; ++dz) {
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

/// A dense IC(0) written out here: S A S + shift I (S and the shift from the factorisation
/// under test; S is checked against its definition first), right-looking elimination whose
/// updates are applied only inside the lower pattern of A. Compares every entry of @a L.
void expectDenseICZero(const SparseLower& A, const SparseLower& L, const Eigen::VectorXd& scale, double shift)
{
    const int n = int(A.rows());
    const Eigen::MatrixXd full = Eigen::MatrixXd(A).selfadjointView<Eigen::Lower>();
    for (int j = 0; j < n; ++j)
        ASSERT_NEAR(scale[j], 1.0 / std::sqrt(full.col(j).norm()), 1e-14 * scale[j]);
    Eigen::MatrixXd M = Eigen::MatrixXd::Zero(n, n);
    Eigen::MatrixXi in = Eigen::MatrixXi::Zero(n, n);
    for (int j = 0; j < n; ++j)
        for (SparseLower::InnerIterator it(A, j); it; ++it) {
            M(it.row(), j) = scale[it.row()] * it.value() * scale[j];
            in(it.row(), j) = 1;
        }
    for (int k = 0; k < n; ++k) M(k, k) += shift;
    for (int k = 0; k < n; ++k) {
        ASSERT_GT(M(k, k), 0.0) << "the reference breaks down at the factor's shift";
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
    for (int j = 0; j < n; ++j) {
        ASSERT_EQ(L.outerIndexPtr()[j], A.outerIndexPtr()[j]);
        for (SparseLower::InnerIterator it(L, j); it; ++it) {
            ASSERT_EQ(in(it.row(), j), 1) << "fill-in at (" << it.row() << ", " << j << ")";
            ASSERT_NEAR(it.value(), M(it.row(), j), 1e-12 * std::max(1.0, std::abs(M(it.row(), j))));
        }
    }
}

} // namespace

TEST(TestIncompleteCholesky, IsTheDenseICZero)
{
    // Diagonally dominant (no shift), weaker diagonals (pivots shrink), an indefinite one (a
    // shift from the start) and one that climbs the doubling shifts; serial and by levels.
    for (const auto& [nx, keep, diag, seed] : {std::tuple<int, double, double, unsigned>{7, 0.5, 40.0, 1},
                                               std::tuple<int, double, double, unsigned>{7, 0.3, 6.0, 2},
                                               std::tuple<int, double, double, unsigned>{6, 0.4, 3.0, 5},
                                               std::tuple<int, double, double, unsigned>{6, 0.4, -2.0, 3},
                                               std::tuple<int, double, double, unsigned>{7, 0.6, 2.0, 4}})
        for (bool threaded : {false, true}) {
            const SparseLower A = randomLower(nx, keep, diag, seed);
            SparseLower L = A;
            Eigen::VectorXd scale;
            tsvdb::fit::IncompleteCholeskyInfo info;
            ASSERT_TRUE(tsvdb::fit::incompleteCholesky(L, scale, 1e-3, threaded, &info)) << nx << " " << keep << " " << diag;
            if (diag <= 2.0) EXPECT_GT(info.attempts, 1) << "the case was meant to restart";
            if (diag == 40.0) EXPECT_EQ(info.attempts, 1);
            EXPECT_EQ(info.shift > 0.0, info.attempts > 1);
            expectDenseICZero(A, L, scale, info.shift);
        }
}

TEST(TestIncompleteCholesky, SameBitsForAnyThreadCountAndRestartSource)
{
    // Wide levels (a short-range stencil on 24^3 unknowns), so the parallel path runs; an
    // indefinite diagonal, so it restarts: from the kept copy, or refilled by the caller.
    const SparseLower A = randomLower(32, 0.3, -0.5, 7, 1);
    SparseLower serial = A;
    Eigen::VectorXd s0;
    tsvdb::fit::IncompleteCholeskyInfo i0;
    ASSERT_TRUE(tsvdb::fit::incompleteCholesky(serial, s0, 1e-3, false, &i0));
    ASSERT_GT(i0.attempts, 1);
    ASSERT_LT(i0.levels, size_t(A.rows()) / 128) << i0.attempts << "levels too narrow for the parallel path";
    for (int threads : {1, 2}) {
        SparseLower L = A;
        Eigen::VectorXd s;
        tsvdb::fit::IncompleteCholeskyInfo info;
        int reloads = 0;
        tbb::task_arena arena(threads);
        bool ok = false;
        arena.execute([&] {
            ok = tsvdb::fit::incompleteCholesky(
                int32_t(L.cols()), L.outerIndexPtr(), L.innerIndexPtr(), L.valuePtr(), s, 1e-3,
                [&] {
                    ++reloads;
                    std::copy(A.valuePtr(), A.valuePtr() + A.nonZeros(), L.valuePtr());
                },
                true, &info);
        });
        ASSERT_TRUE(ok);
        EXPECT_EQ(reloads, info.attempts - 1);
        EXPECT_EQ(info.attempts, i0.attempts);
        EXPECT_EQ(info.shift, i0.shift);
        for (Eigen::Index k = 0; k < A.nonZeros(); ++k) ASSERT_EQ(L.valuePtr()[k], serial.valuePtr()[k]) << k;
        for (Eigen::Index j = 0; j < A.cols(); ++j) ASSERT_EQ(s[j], s0[j]);
    }
}

TEST(TestIncompleteCholesky, RejectsAColumnWithoutItsDiagonalFirst)
{
    SparseLower A = randomLower(3, 0.5, 10.0, 1);
    A.makeCompressed();
    std::swap(A.innerIndexPtr()[A.outerIndexPtr()[4]], A.innerIndexPtr()[A.outerIndexPtr()[4] + 1]);
    Eigen::VectorXd s;
    EXPECT_THROW(tsvdb::fit::incompleteCholesky(A, s), tsvdb::ValueError);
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

