// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/NormalMatrixDetail.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <algorithm>
#include <cstring>
#include <string>
#include <type_traits>

namespace tsvdb {
namespace fit {
namespace detail {

using util::forRange;

/// Y = A X for several columns at once, reading the stored lower triangle once: row r adds
/// a_rc x_c to y_r and mirrors a_rc x_r into y_c (c < r). The even row blocks run in
/// parallel, then the odd ones (RowOperator::blocks: no two blocks of a pass write the same
/// y), each block's rows in order, so every y sums its terms in a fixed order: the result
/// does not depend on the thread count. The columns are interleaved (one cache line of X and Y
/// per non-zero). @a scratch: the caller's, for the interleaved X and Y.
void multiplySymmetric(const RowOperator& A, const Eigen::MatrixXd& X, Eigen::MatrixXd& Y,
                       std::vector<double>& scratch, bool threaded)
{
    const int ch = int(X.cols());
    const size_t n = A.n, w = size_t(ch);
    // Three channels with AVX: a stride of four (lane 3 zero) for the vector kernel.
    const bool avx = w == 3 && kernels::haveAvx();
    const size_t stride = avx ? 4 : w;
    Y.resize(X.rows(), X.cols());
    scratch.resize(2 * n * stride);
    double* xi = scratch.data();
    double* yi = scratch.data() + n * stride;
    forRange(n, threaded, 8192, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r)
            for (size_t j = 0; j < stride; ++j) {
                xi[r * stride + j] = j < w ? X(Eigen::Index(r), Eigen::Index(j)) : 0.0;
                yi[r * stride + j] = 0.0;
            }
    });
    const size_t nb = A.blocks.size() - 1;
    // The channel count is a compile-time constant in the row loop: the sums stay in
    // registers and the channel loops unroll (same operations in the same order).
    auto pass = [&](auto* val, size_t parity, auto width) {
        constexpr size_t W = decltype(width)::value;
        forRange((nb + 1 - parity) / 2, threaded, 1, [&](size_t b, size_t e) {
            for (size_t q = b; q < e; ++q) {
                const size_t blk = 2 * q + parity;
                if (avx) { // the same operations, four lanes at once
                    kernels::symmetricRows4(A.outer, A.inner, val, A.blocks[blk], A.blocks[blk + 1], xi, yi);
                    continue;
                }
                for (size_t r = A.blocks[blk]; r < A.blocks[blk + 1]; ++r) {
                    double acc[W], xr[W];
                    for (size_t j = 0; j < W; ++j) {
                        acc[j] = 0.0;
                        xr[j] = xi[r * W + j];
                    }
                    const int32_t last = A.outer[r + 1] - 1; // the diagonal
                    for (int32_t k = A.outer[r]; k < last; ++k) {
                        const double v = double(val[k]);
                        const size_t c = size_t(A.inner[k]);
                        const double* xc = xi + c * W;
                        double* yc = yi + c * W;
                        for (size_t j = 0; j < W; ++j) {
                            acc[j] += v * xc[j];
                            yc[j] += v * xr[j];
                        }
                    }
                    const double v = double(val[last]);
                    for (size_t j = 0; j < W; ++j) acc[j] += v * xr[j];
                    for (size_t j = 0; j < W; ++j) yi[r * W + j] += acc[j];
                }
            }
        });
    };
    auto passes = [&](auto width) {
        for (size_t parity = 0; parity < 2; ++parity) {
            if (A.vd) pass(A.vd, parity, width);
            else pass(A.vf, parity, width);
        }
    };
    switch (w) {
    case 1: passes(std::integral_constant<size_t, 1>()); break;
    case 2: passes(std::integral_constant<size_t, 2>()); break;
    case 3: passes(std::integral_constant<size_t, 3>()); break;
    default: throw ValueError("internal error: " + std::to_string(w) + " channels in a product");
    }
    forRange(n, threaded, 8192, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r)
            for (size_t j = 0; j < w; ++j) Y(Eigen::Index(r), Eigen::Index(j)) = yi[r * stride + j];
    });
}

/// Z(:, c) = M^-1 R(:, c) for the columns listed, with the incomplete-Cholesky factor
/// M = S^-1 L L^T S^-1 (Eigen's factor and scaling), reading L once for all columns instead
/// of once per column. Same operations per column as Eigen's own solve. @a t: scratch.
void applyPreconditioner(const PrunedIncompleteCholesky& M, const Eigen::MatrixXd& R, Eigen::MatrixXd& Z,
                         const std::vector<int>& cols, std::vector<double>& t)
{
    const Eigen::VectorXd& S = M.scaling();
    const int32_t n = M.size();
    const int m = int(cols.size());
    if (m == 0) return;
    const int32_t* outer = M.outer();
    const int32_t* inner = M.inner();
    const double* val = M.values();
    const float* valf = M.singleValues();
    // Three columns with AVX: a stride of four (lane 3 zero) for the vector kernel.
    const bool avx = m == 3 && kernels::haveAvx();
    const size_t stride = avx ? 4 : size_t(m);
    t.resize(size_t(n) * stride);
    for (int32_t i = 0; i < n; ++i)
        for (size_t q = 0; q < stride; ++q)
            t[size_t(i) * stride + q] = q < size_t(m) ? S[i] * R(i, cols[q]) : 0.0;
    // The two triangular sweeps, with the column count a compile-time constant (the sums stay
    // in registers; same operations in the same order), reading the factor in double or, with
    // mixed precision, float (sums in double either way).
    auto sweepsT = [&](auto count, const auto* val) {
        constexpr int M = decltype(count)::value;
        // L y = x, column by column of L (the diagonal entry comes first in each column).
        for (int32_t j = 0; j < n; ++j) {
            double* tj = t.data() + size_t(j) * size_t(M);
            const double d = val[outer[j]];
            double y[M];
            for (int q = 0; q < M; ++q) y[q] = tj[q] = tj[q] / d;
            for (int32_t k = outer[j] + 1; k < outer[j + 1]; ++k) {
                double* ti = t.data() + size_t(inner[k]) * size_t(M);
                const double l = val[k];
                for (int q = 0; q < M; ++q) ti[q] -= y[q] * l;
            }
        }
        // L^T z = y, row by row of L^T (= column of L), last first.
        for (int32_t j = n - 1; j >= 0; --j) {
            double acc[M];
            double* tj = t.data() + size_t(j) * size_t(M);
            for (int q = 0; q < M; ++q) acc[q] = tj[q];
            for (int32_t k = outer[j] + 1; k < outer[j + 1]; ++k) {
                const double* ti = t.data() + size_t(inner[k]) * size_t(M);
                const double l = val[k];
                for (int q = 0; q < M; ++q) acc[q] -= l * ti[q];
            }
            const double d = val[outer[j]];
            for (int q = 0; q < M; ++q) tj[q] = acc[q] / d;
        }
    };
    auto sweeps = [&](auto count) {
        if (avx && valf) kernels::triangularSweeps4(n, outer, inner, valf, t.data());
        else if (avx) kernels::triangularSweeps4(n, outer, inner, val, t.data());
        else if (valf) sweepsT(count, valf);
        else sweepsT(count, val);
    };
    switch (m) {
    case 1: sweeps(std::integral_constant<int, 1>()); break;
    case 2: sweeps(std::integral_constant<int, 2>()); break;
    case 3: sweeps(std::integral_constant<int, 3>()); break;
    default: throw ValueError("internal error: " + std::to_string(m) + " columns in a preconditioner solve");
    }
    for (int32_t i = 0; i < n; ++i)
        for (int q = 0; q < m; ++q) Z(i, cols[size_t(q)]) = S[i] * t[size_t(i) * stride + size_t(q)];
}

/// Preconditioned conjugate gradients for the columns of B together: every column runs its own
/// recurrence (the same iterates as a solve per column), but each iteration reads the matrix
/// and the preconditioner once for all of them, and the product runs on all threads. A column
/// stops when the largest entry of its preconditioned residual M^-1 r, an estimate of the
/// largest control-value correction still to come, is at most @a stepTol. Unlike
/// ||r|| / ||b||, this does not loosen with the size of the lattice, so a warm start after a
/// local refinement still resolves the change. Returns the largest iteration count.
int solveMultiCG(const RowOperator& A, const PrunedIncompleteCholesky& M, const Eigen::MatrixXd& B, Eigen::MatrixXd& X,
                 double stepTol, int maxIter, bool threaded, const std::function<bool()>& cancel)
{
    const int ch = int(B.cols());
    Eigen::MatrixXd R, Z, P, Q;
    std::vector<double> scratch; // interleaved columns, reused by every product and solve
    multiplySymmetric(A, X, Q, scratch, threaded);
    R = B - Q;
    std::vector<double> rz(B.cols());
    std::vector<bool> active(B.cols(), true);
    Z.resize(R.rows(), ch);
    std::vector<int> cols;
    for (int c = 0; c < ch; ++c) cols.push_back(c);
    applyPreconditioner(M, R, Z, cols, scratch);
    for (int c = 0; c < ch; ++c) {
        rz[size_t(c)] = R.col(c).dot(Z.col(c));
        if (!(Z.col(c).lpNorm<Eigen::Infinity>() > stepTol)) active[size_t(c)] = false;
    }
    P = Z;
    int iters = 0;
    while (iters < maxIter && std::find(active.begin(), active.end(), true) != active.end()) {
        if (cancel && cancel()) throw Cancelled("fit cancelled");
        multiplySymmetric(A, P, Q, scratch, threaded);
        ++iters;
        cols.clear();
        for (int c = 0; c < ch; ++c) {
            if (!active[size_t(c)]) continue;
            const double alpha = rz[size_t(c)] / P.col(c).dot(Q.col(c));
            X.col(c) += alpha * P.col(c);
            R.col(c) -= alpha * Q.col(c);
            cols.push_back(c);
        }
        applyPreconditioner(M, R, Z, cols, scratch);
        for (int c : cols) {
            if (!(Z.col(c).lpNorm<Eigen::Infinity>() > stepTol)) {
                active[size_t(c)] = false;
                continue;
            }
            const double rzNew = R.col(c).dot(Z.col(c));
            P.col(c) = Z.col(c) + (rzNew / rz[size_t(c)]) * P.col(c);
            rz[size_t(c)] = rzNew;
        }
    }
    return iters;
}

} // namespace detail
} // namespace fit
} // namespace tsvdb
