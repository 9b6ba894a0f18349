// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/IncompleteCholesky.h>

#include <Eigen/IterativeLinearSolvers> // Eigen::internal::QuickSplit

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace tsvdb {
namespace fit {

bool incompleteCholesky(SparseLower& L, Eigen::VectorXd& scale, double initialShift)
{
    using VectorSx = Eigen::Matrix<double, Eigen::Dynamic, 1>;
    using VectorIx = Eigen::Matrix<int32_t, Eigen::Dynamic, 1>;
    L.makeCompressed();
    const Eigen::Index n = L.cols();
    const Eigen::Index nnz = L.nonZeros();
    double* vals = L.valuePtr();
    int32_t* rowIdx = L.innerIndexPtr();
    const int32_t* colPtr = L.outerIndexPtr();
    std::vector<int32_t> firstElt(size_t(std::max<Eigen::Index>(n, 1)));
    // listCol[j]: the columns that update column j, in the order Eigen's lists hold them;
    // freed once column j is done.
    std::vector<std::vector<int32_t>> listCol(static_cast<size_t>(n));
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
    for (Eigen::Index j = 0; j < n; ++j) {
        for (Eigen::Index k = colPtr[j]; k < colPtr[j + 1]; ++k) vals[k] *= scale(j) * scale(rowIdx[k]);
        mindiag = std::min(vals[colPtr[j]], mindiag);
    }
    const std::vector<double> saveVals(vals, vals + nnz);
    const std::vector<int32_t> saveRows(rowIdx, rowIdx + nnz);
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
            listCol[size_t(rowIdx[jk])].push_back(int32_t(col));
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
            std::vector<int32_t>& updates = listCol[size_t(j)];
            for (size_t u = 0; u < updates.size(); ++u) { // updateList may append to later lists only
                const int32_t k = updates[u];
                Eigen::Index jk = firstElt[size_t(k)];
                const double vjk = vals[jk];
                jk += 1;
                for (Eigen::Index i = jk; i < colPtr[k + 1]; ++i) {
                    const int32_t l = rowIdx[i];
                    if (colPattern[size_t(l)] < 0) {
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
            std::vector<int32_t>().swap(updates);

            if (diag <= 0.0) { // breakdown: restart from A with a larger shift
                if (++iter >= 10) return false;
                shift = std::max(initialShift, 2.0 * shift);
                std::copy(saveVals.begin(), saveVals.end(), vals);
                std::copy(saveRows.begin(), saveRows.end(), rowIdx);
                std::fill(colPattern.begin(), colPattern.end(), -1);
                for (auto& lc : listCol) std::vector<int32_t>().swap(lc);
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
            // Keep the p largest entries, p = the column's entry count below the diagonal.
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
