// SPDX-License-Identifier: Apache-2.0
/// @file IncompleteCholesky.h
/// @brief In-place incomplete Cholesky factorisation without fill-in, IC(0), in parallel by
/// levels of its dependency graph, with the scaling and shifted restarts of Lin and More
/// (SIAM J. Sci. Comput. 21(1), 1999; Eigen::IncompleteCholesky's rule).
///
/// The factor keeps the input's pattern, so it is computed in place with no working copy of
/// the matrix. Column j depends only on the columns k < j of its row's entries; the columns of
/// one level (those whose dependencies all lie in earlier levels) are independent and are
/// computed in parallel. Every column sums its updates in the same order whatever computes it,
/// so the factor is bit-identical for any thread count.
#pragma once

#include <Eigen/Sparse>

#include <cstdint>
#include <functional>

namespace tsvdb {
namespace fit {

using SparseLower = Eigen::SparseMatrix<double, Eigen::ColMajor, int32_t>;

/// What a factorisation did: the diagonal shift of the scaled matrix that it succeeded with
/// (0 when none was needed) and its attempts (1 + restarts).
struct IncompleteCholeskyInfo {
    double shift = 0.0;
    int attempts = 0;
    size_t levels = 0; ///< levels of the dependency graph (the parallel steps of one attempt)
};

/// IC(0) of the lower triangle of a symmetric matrix A held in compressed columns (@a nCols
/// columns, starts @a colPtr, rows @a rowIdx ascending in each column with the diagonal
/// first, values @a vals), in place: on return @a vals hold the factor L and @a scale the
/// diagonal scaling S, so that A ~ S^-1 L L^T S^-1. S is the inverse fourth root of A's column
/// sums of squares. A breakdown (a pivot that is not positive) restarts from A with a diagonal
/// shift of the scaled matrix starting at @a initialShift and doubling, at most ten times;
/// should every attempt break down it returns false (@a vals then hold no factor).
/// With @a reload, a restart calls it to refill @a vals with A's values (no copy of A is kept
/// here); without, a copy of the values is kept for restarts.
bool incompleteCholesky(int32_t nCols, const int32_t* colPtr, const int32_t* rowIdx, double* vals,
                        Eigen::VectorXd& scale, double initialShift, const std::function<void()>& reload,
                        bool threaded, IncompleteCholeskyInfo* info = nullptr);

/// The same on an Eigen matrix (compressed, rows sorted: the diagonal first in each column).
bool incompleteCholesky(SparseLower& L, Eigen::VectorXd& scale, double initialShift = 1e-3, bool threaded = false,
                        IncompleteCholeskyInfo* info = nullptr);

} // namespace fit
} // namespace tsvdb
