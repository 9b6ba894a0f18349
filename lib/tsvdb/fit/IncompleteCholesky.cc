// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/IncompleteCholesky.h>

#include <Eigen/IterativeLinearSolvers> // Eigen::internal::QuickSplit

#include <algorithm>
#include <cmath>
#include <limits>
#include <functional>
#include <vector>

namespace tsvdb {
namespace fit {

bool incompleteCholesky(SparseLower& L, Eigen::VectorXd& scale, double initialShift)
{
    L.makeCompressed();
    return incompleteCholesky(int32_t(L.cols()), L.outerIndexPtr(), L.innerIndexPtr(), L.valuePtr(), scale,
                              initialShift, {});
}

bool incompleteCholesky(int32_t nCols, const int32_t* colPtr, int32_t* rowIdx, double* vals, Eigen::VectorXd& scale,
                        double initialShift, const std::function<void(int32_t)>& reload, Fill fill)
{
    const bool noFill = fill == Fill::None;
    using VectorSx = Eigen::Matrix<double, Eigen::Dynamic, 1>;
    using VectorIx = Eigen::Matrix<int32_t, Eigen::Dynamic, 1>;
    const Eigen::Index n = nCols;
    const Eigen::Index nnz = colPtr[n];
    std::vector<int32_t> firstElt(size_t(std::max<Eigen::Index>(n, 1)));
    // The columns that update column j, in the order Eigen's lists hold them (first in, first
    // out): singly linked lists in one pool whose nodes are reused once column j is done, so
    // the lists never hold more than the pending updates and leave no scattered allocations.
    std::vector<int32_t> listHead(size_t(n), -1), listTail(size_t(n), -1);
    std::vector<int32_t> nodeCol, nodeNext;
    int32_t freeNode = -1;
    auto listAppend = [&](int32_t list, int32_t col) {
        int32_t node = freeNode;
        if (node >= 0) {
            freeNode = nodeNext[size_t(node)];
        } else {
            node = int32_t(nodeCol.size());
            nodeCol.push_back(0);
            nodeNext.push_back(0);
        }
        nodeCol[size_t(node)] = col;
        nodeNext[size_t(node)] = -1;
        if (listTail[size_t(list)] >= 0) nodeNext[size_t(listTail[size_t(list)])] = node;
        else listHead[size_t(list)] = node;
        listTail[size_t(list)] = node;
    };
    VectorSx colVals(n);
    VectorIx colIrow(n);
    std::vector<int32_t> colPattern(size_t(n), -1);

    // The scaling factors (the fourth root of the column sums of squares of A).
    scale.setZero(n);
    for (Eigen::Index j = 0; j < n; ++j)
        for (Eigen::Index k = colPtr[j]; k < colPtr[j + 1]; ++k) {
            scale(j) += vals[k] * vals[k];
            if (rowIdx[k] != j) scale(rowIdx[k]) += vals[k] * vals[k];
        }
    scale = scale.cwiseSqrt().cwiseSqrt();
    for (Eigen::Index j = 0; j < n; ++j)
        scale(j) = scale(j) > std::numeric_limits<double>::min() ? 1.0 / scale(j) : 1.0;
    double mindiag = std::numeric_limits<double>::max();
    auto applyScale = [&](Eigen::Index columns) {
        for (Eigen::Index j = 0; j < columns; ++j) {
            for (Eigen::Index k = colPtr[j]; k < colPtr[j + 1]; ++k) vals[k] *= scale(j) * scale(rowIdx[k]);
            mindiag = std::min(vals[colPtr[j]], mindiag);
        }
    };
    applyScale(n);
    // A restart starts again from the scaled input. A breakdown in column j has changed the
    // columns before j and the diagonals of the others only: with @a reload, the caller refills
    // columns 0..j (scaled again here, the same operations) and the other diagonals come from
    // a copy; else everything comes from a copy kept here.
    std::vector<double> saveVals, saveDiag;
    std::vector<int32_t> saveRows;
    if (reload) {
        saveDiag.resize(size_t(n));
        for (Eigen::Index j = 0; j < n; ++j) saveDiag[size_t(j)] = vals[colPtr[j]];
    } else {
        saveVals.assign(vals, vals + nnz);
        saveRows.assign(rowIdx, rowIdx + nnz);
    }
    double shift = 0.0;
    if (mindiag <= 0.0) shift = initialShift - mindiag;

    // Move the smallest row index of column col's entries from jk on to jk, and list col for
    // the column of that row.
    auto updateList = [&](Eigen::Index col, Eigen::Index jk) {
        if (jk < colPtr[col + 1]) {
            Eigen::Index minpos = jk;
            for (Eigen::Index i = jk + 1; i < colPtr[col + 1]; ++i)
                if (rowIdx[i] < rowIdx[minpos]) minpos = i;
            if (rowIdx[minpos] != rowIdx[jk]) {
                std::swap(rowIdx[jk], rowIdx[minpos]);
                std::swap(vals[jk], vals[minpos]);
            }
            firstElt[size_t(col)] = int32_t(jk);
            listAppend(rowIdx[jk], int32_t(col));
        }
    };

    for (int iter = 0;;) {
        for (Eigen::Index j = 0; j < n; ++j) vals[colPtr[j]] += shift;
        bool broke = false;
        for (Eigen::Index j = 0; j < n; ++j) {
            // Left-looking: load column j, then the updates of the columns listed for it.
            double diag = vals[colPtr[j]];
            Eigen::Index colNnz = 0;
            for (Eigen::Index i = colPtr[j] + 1; i < colPtr[j + 1]; ++i) {
                const int32_t l = rowIdx[i];
                colVals(colNnz) = vals[i];
                colIrow(colNnz) = l;
                colPattern[size_t(l)] = int32_t(colNnz);
                ++colNnz;
            }
            for (int32_t node = listHead[size_t(j)]; node >= 0;) { // updateList appends to later lists only
                const int32_t k = nodeCol[size_t(node)];
                const int32_t next = nodeNext[size_t(node)];
                nodeNext[size_t(node)] = freeNode; // the node is free again
                freeNode = node;
                node = next;
                Eigen::Index jk = firstElt[size_t(k)];
                const double vjk = vals[jk];
                jk += 1;
                for (Eigen::Index i = jk; i < colPtr[k + 1]; ++i) {
                    const int32_t l = rowIdx[i];
                    if (colPattern[size_t(l)] < 0) {
                        if (noFill) continue; // (l, j) is outside the pattern: dropped
                        colVals(colNnz) = vals[i] * vjk;
                        colIrow(colNnz) = l;
                        colPattern[size_t(l)] = int32_t(colNnz);
                        ++colNnz;
                    } else {
                        colVals(colPattern[size_t(l)]) -= vals[i] * vjk;
                    }
                }
                updateList(k, jk);
            }
            listHead[size_t(j)] = listTail[size_t(j)] = -1;

            if (diag <= 0.0) { // breakdown: restart from A with a larger shift
                if (++iter >= 10) return false;
                shift = std::max(initialShift, 2.0 * shift);
                if (reload) {
                    reload(int32_t(j + 1));
                    applyScale(j + 1);
                    for (Eigen::Index c = j + 1; c < n; ++c) vals[colPtr[c]] = saveDiag[size_t(c)];
                } else {
                    std::copy(saveVals.begin(), saveVals.end(), vals);
                    std::copy(saveRows.begin(), saveRows.end(), rowIdx);
                }
                std::fill(colPattern.begin(), colPattern.end(), -1);
                std::fill(listHead.begin(), listHead.end(), -1);
                std::fill(listTail.begin(), listTail.end(), -1);
                nodeCol.clear();
                nodeNext.clear();
                freeNode = -1;
                broke = true;
                break;
            }
            const double rdiag = std::sqrt(diag);
            vals[colPtr[j]] = rdiag;
            for (Eigen::Index k = 0; k < colNnz; ++k) {
                const Eigen::Index i = colIrow[k];
                colVals(k) /= rdiag;
                vals[colPtr[i]] -= colVals(k) * colVals(k);
            }
            // Keep the p largest entries, p = the column's entry count below the diagonal
            // (without fill-in, all of them: the split only reorders).
            const Eigen::Index p = colPtr[j + 1] - colPtr[j] - 1;
            Eigen::Ref<VectorSx> cvals = colVals.head(colNnz);
            Eigen::Ref<VectorIx> cirow = colIrow.head(colNnz);
            Eigen::internal::QuickSplit(cvals, cirow, p);
            Eigen::Index cpt = 0;
            for (Eigen::Index i = colPtr[j] + 1; i < colPtr[j + 1]; ++i) {
                vals[i] = colVals(cpt);
                rowIdx[i] = colIrow(cpt);
                colPattern[size_t(colIrow(cpt))] = -1;
                ++cpt;
            }
            updateList(j, colPtr[j] + 1);
        }
        if (!broke) return true;
    }
}

} // namespace fit
} // namespace tsvdb
