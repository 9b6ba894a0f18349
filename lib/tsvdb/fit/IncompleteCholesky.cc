// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/IncompleteCholesky.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <tbb/enumerable_thread_specific.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

namespace tsvdb {
namespace fit {

namespace {

/// The pattern's rows and levels, from the column structure alone.
struct Structure {
    std::vector<int32_t> rowStart; ///< row j's entries (j, k), k < j: rowPos[rowStart[j] .. rowStart[j + 1])
    std::vector<int32_t> rowPos;   ///< their positions in the column arrays, k ascending
    std::vector<int32_t> order;    ///< the columns level by level, ascending within a level
    std::vector<size_t> levelStart;

    Structure(int32_t n, const int32_t* colPtr, const int32_t* rowIdx)
    {
        for (int32_t j = 0; j < n; ++j) {
            const int32_t c0 = colPtr[j], c1 = colPtr[j + 1];
            if (c1 <= c0 || rowIdx[c0] != j)
                throw ValueError("incompleteCholesky: column " + std::to_string(j) + " does not start with its diagonal");
            for (int32_t q = c0 + 1; q < c1; ++q)
                if (rowIdx[q] <= rowIdx[q - 1] || rowIdx[q] >= n)
                    throw ValueError("incompleteCholesky: the rows of column " + std::to_string(j) +
                                     " do not ascend within the matrix");
        }
        // Rows by a counting transpose: column k's entries go to their rows in ascending k.
        rowStart.assign(size_t(n) + 1, 0);
        for (int32_t k = 0; k < n; ++k)
            for (int32_t q = colPtr[k] + 1; q < colPtr[k + 1]; ++q) ++rowStart[size_t(rowIdx[q]) + 1];
        for (int32_t j = 0; j < n; ++j) rowStart[size_t(j) + 1] += rowStart[size_t(j)];
        rowPos.resize(size_t(rowStart[size_t(n)]));
        {
            std::vector<int32_t> next(rowStart.begin(), rowStart.end() - 1);
            for (int32_t k = 0; k < n; ++k)
                for (int32_t q = colPtr[k] + 1; q < colPtr[k + 1]; ++q) rowPos[size_t(next[size_t(rowIdx[q])]++)] = q;
        }
        // Level of column j: one more than the deepest column it depends on (its row's k). In
        // ascending k, column k's level is final when its entries pass it on.
        std::vector<int32_t> level(size_t(n), 0);
        int32_t depth = 0;
        for (int32_t k = 0; k < n; ++k) {
            depth = std::max(depth, level[size_t(k)] + 1);
            for (int32_t q = colPtr[k] + 1; q < colPtr[k + 1]; ++q)
                level[size_t(rowIdx[q])] = std::max(level[size_t(rowIdx[q])], level[size_t(k)] + 1);
        }
        levelStart.assign(size_t(depth) + 1, 0);
        for (int32_t j = 0; j < n; ++j) ++levelStart[size_t(level[size_t(j)]) + 1];
        for (int32_t l = 0; l < depth; ++l) levelStart[size_t(l) + 1] += levelStart[size_t(l)];
        order.resize(size_t(n));
        std::vector<size_t> next(levelStart.begin(), levelStart.end() - 1);
        for (int32_t j = 0; j < n; ++j) order[next[size_t(level[size_t(j)])]++] = j;
    }
};

} // namespace

bool incompleteCholesky(int32_t nCols, const int32_t* colPtr, const int32_t* rowIdx, double* vals,
                        Eigen::VectorXd& scale, double initialShift, const std::function<void()>& reload,
                        bool threaded, IncompleteCholeskyInfo* info)
{
    const int32_t n = nCols;
    const size_t nnz = size_t(colPtr[n]);
    const Structure st(n, colPtr, rowIdx);
    if (info) *info = IncompleteCholeskyInfo{0.0, 0, st.levelStart.size() - 1};
    constexpr size_t kGrain = 64;

    // The scaling factors: the inverse fourth root of A's column sums of squares (its column
    // from the diagonal down, and its row), summed in a fixed order per column.
    scale.resize(n);
    util::forRange(size_t(n), threaded, 1024, [&](size_t b, size_t e) {
        for (size_t j = b; j < e; ++j) {
            double s = 0.0;
            for (int32_t q = colPtr[j]; q < colPtr[j + 1]; ++q) s += vals[q] * vals[q];
            for (int32_t r = st.rowStart[j]; r < st.rowStart[j + 1]; ++r) {
                const double v = vals[st.rowPos[size_t(r)]];
                s += v * v;
            }
            s = std::sqrt(std::sqrt(s));
            scale[Eigen::Index(j)] = s > std::numeric_limits<double>::min() ? 1.0 / s : 1.0;
        }
    });
    auto applyScale = [&] {
        util::forRange(size_t(n), threaded, 1024, [&](size_t b, size_t e) {
            for (size_t j = b; j < e; ++j)
                for (int32_t q = colPtr[j]; q < colPtr[j + 1]; ++q) vals[q] *= scale[Eigen::Index(j)] * scale[rowIdx[q]];
        });
    };
    applyScale();
    double mindiag = std::numeric_limits<double>::max();
    for (int32_t j = 0; j < n; ++j) mindiag = std::min(mindiag, vals[colPtr[j]]);
    std::vector<double> saved;
    if (!reload) saved.assign(vals, vals + nnz);
    double shift = 0.0;
    if (mindiag <= 0.0) shift = initialShift - mindiag;

    // Column j from the finished columns of its row; false on breakdown. @a map: -1 for every
    // row on entry and on return.
    auto column = [&](int32_t j, int32_t* map) {
        const int32_t c0 = colPtr[j], c1 = colPtr[j + 1];
        for (int32_t q = c0 + 1; q < c1; ++q) map[rowIdx[q]] = q;
        double d = vals[c0];
        for (int32_t r = st.rowStart[size_t(j)]; r < st.rowStart[size_t(j) + 1]; ++r) {
            const int32_t p = st.rowPos[size_t(r)]; // (j, k) in column k
            const double ljk = vals[p];
            d -= ljk * ljk;
            // Column k's rows below j: they ascend, and the next column starts with its
            // diagonal, row k + 1 <= j, which ends the loop.
            for (int32_t q = p + 1; rowIdx[q] > j; ++q) {
                const int32_t m = map[rowIdx[q]];
                if (m >= 0) vals[m] -= vals[q] * ljk;
            }
        }
        for (int32_t q = c0 + 1; q < c1; ++q) map[rowIdx[q]] = -1;
        if (!(d > 0.0)) return false;
        const double rd = std::sqrt(d);
        vals[c0] = rd;
        for (int32_t q = c0 + 1; q < c1; ++q) vals[q] /= rd;
        return true;
    };

    tbb::enumerable_thread_specific<std::vector<int32_t>> maps([n] { return std::vector<int32_t>(size_t(n), -1); });
    for (int attempt = 1;; ++attempt) {
        if (info) info->attempts = attempt;
        for (int32_t j = 0; j < n; ++j) vals[colPtr[j]] += shift;
        bool ok = true;
        if (!threaded) {
            int32_t* map = maps.local().data();
            for (int32_t j = 0; j < n && ok; ++j) ok = column(j, map);
        } else {
            std::atomic<bool> broke{false};
            for (size_t l = 0; l + 1 < st.levelStart.size() && !broke.load(); ++l) {
                const size_t b = st.levelStart[l], e = st.levelStart[l + 1];
                auto run = [&](size_t lo, size_t hi) {
                    int32_t* map = maps.local().data();
                    for (size_t i = lo; i < hi; ++i)
                        if (!column(st.order[i], map)) broke.store(true, std::memory_order_relaxed);
                };
                if (e - b < 2 * kGrain) run(b, e);
                else
                    tbb::parallel_for(tbb::blocked_range<size_t>(b, e, kGrain),
                                      [&](const tbb::blocked_range<size_t>& r) { run(r.begin(), r.end()); });
            }
            ok = !broke.load();
        }
        if (ok) {
            if (info) info->shift = shift;
            return true;
        }
        if (attempt >= 10) return false;
        shift = std::max(initialShift, 2.0 * shift);
        if (reload) {
            reload();
            applyScale();
        } else {
            std::copy(saved.begin(), saved.end(), vals);
        }
    }
}

bool incompleteCholesky(SparseLower& L, Eigen::VectorXd& scale, double initialShift, bool threaded,
                        IncompleteCholeskyInfo* info)
{
    L.makeCompressed();
    return incompleteCholesky(int32_t(L.cols()), L.outerIndexPtr(), L.innerIndexPtr(), L.valuePtr(), scale,
                              initialShift, {}, threaded, info);
}

} // namespace fit
} // namespace tsvdb
