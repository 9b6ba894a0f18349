// SPDX-License-Identifier: Apache-2.0
/// @file IncompleteCholesky.h
/// @brief In-place incomplete Cholesky factorisation with limited memory (Lin and More, SIAM J.
/// Sci. Comput. 21(1), 1999): the algorithm of Eigen::IncompleteCholesky with natural ordering,
/// operation for operation, without its working copies.
///
/// Eigen's version copies the matrix into its factor and again for a restart, and keeps one
/// std::list node per column update for the whole factorisation (about 44 bytes per stored
/// entry beyond the input). Here the input becomes the factor, the update lists of a column
/// are freed once the column is done, and the restart copy is the only extra one.
#pragma once

#include <Eigen/Sparse>

#include <cstdint>
#include <functional>

namespace tsvdb {
namespace fit {

using SparseLower = Eigen::SparseMatrix<double, Eigen::ColMajor, int32_t>;

/// Factorise the lower triangle @a L of a symmetric matrix A (column-major, each column's
/// diagonal entry first) in place: on return L holds the factor, whose columns keep their
/// entry counts (the largest entries after the updates; rows not sorted after the first),
/// and @a scale the diagonal scaling S, so that A ~ S^-1 L L^T S^-1. A breakdown (a
/// non-positive pivot) restarts from A with a diagonal shift starting at @a initialShift and
/// doubling, at most ten times. Returns false when every attempt broke down. The factor is
/// Eigen::IncompleteCholesky<double, Eigen::Lower, Eigen::NaturalOrdering<int32_t>>'s, bit for
/// bit (tested).
bool incompleteCholesky(SparseLower& L, Eigen::VectorXd& scale, double initialShift = 1e-3);

/// Fill-in rule of the factorisation: Eigen's (each column keeps its entry count, the largest
/// of its pattern and its fill-in), or none (IC(0): the factor has the input's pattern, and
/// updates that would fill a position outside it are dropped).
enum class Fill { Eigen, None };

/// The same on compressed columns held by the caller (@a nCols columns, starts @a colPtr,
/// rows @a rowIdx, values @a vals). With @a reload, a restart calls reload(m) to refill the
/// rows and values of columns 0..m-1 with the input again (a breakdown changes no other
/// column but its diagonal, kept here): no copy of the input (12 bytes per entry), and a
/// restart after an early breakdown costs little.
/// With Fill::None, the factor of the scaled (and shifted) matrix is IC(0)'s (tested against
/// a dense IC(0)), with the same scaling and restarts.
bool incompleteCholesky(int32_t nCols, const int32_t* colPtr, int32_t* rowIdx, double* vals, Eigen::VectorXd& scale,
                        double initialShift, const std::function<void(int32_t)>& reload, Fill fill = Fill::Eigen);

} // namespace fit
} // namespace tsvdb
