// SPDX-License-Identifier: Apache-2.0
/// @file NormalMatrixDetail.h
/// @brief Internal to lib/tsvdb/fit (not installed): the assembled normal matrix (lower
/// triangle), its incomplete-Cholesky preconditioner, the symmetric product and the
/// multi-column preconditioned conjugate gradients that solve it (NormalMatrix.cc).
#pragma once

#include <functional>

#include <tsvdb/fit/IncompleteCholesky.h>
#include <tsvdb/fit/Kernels.h>
#include <tsvdb/lattice/TLattice.h>
#include <tsvdb/util/Parallel.h>

#include <Eigen/Dense>
#include <Eigen/Sparse>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <new>
#include <vector>

namespace tsvdb {
namespace fit {
namespace detail {

/// The lower triangle (diagonal last in each row) of the symmetric normal matrix, row-major.
/// Its values are assembled in double; with mixed precision they are then narrowed to float
/// in place (narrowToFloat), which halves the matrix for the solve without a second copy.
struct LowerMatrix {
    int32_t n = 0;
    std::vector<int32_t> outer; ///< n + 1 row starts
    /// Columns, ascending per row (not value-initialised: the pattern writes every entry).
    std::vector<int32_t, lattice::DefaultInitAllocator<int32_t>> inner;
    bool single = false;        ///< the values are float (else double)
    int32_t rows() const { return n; }
    int64_t nonZeros() const { return int64_t(inner.size()); }
    double* values() { return single ? nullptr : static_cast<double*>(mValues.get()); }
    const double* values() const { return single ? nullptr : static_cast<const double*>(mValues.get()); }
    float* floatValues() { return single ? static_cast<float*>(mValues.get()) : nullptr; }
    const float* floatValues() const { return single ? static_cast<const float*>(mValues.get()) : nullptr; }
    /// Zeroed double values, one per non-zero.
    void assignZeros()
    {
        const size_t nnz = std::max<size_t>(inner.size(), 1);
        mValues.reset(std::calloc(nnz, sizeof(double)));
        if (!mValues) throw std::bad_alloc();
        single = false;
    }
    /// Double values to float, in place: float k takes bytes [4k, 4k + 4), which only held
    /// doubles before k, already read. The block then shrinks to half (a large block:
    /// remapped, not copied).
    void narrowToFloat()
    {
        if (single) return;
        char* bytes = static_cast<char*>(mValues.get());
        for (size_t k = 0; k < inner.size(); ++k) {
            double d;
            std::memcpy(&d, bytes + 8 * k, sizeof(d));
            const float f = float(d);
            std::memcpy(bytes + 4 * k, &f, sizeof(f));
        }
        void* shrunk = std::realloc(mValues.get(), std::max<size_t>(inner.size(), 1) * sizeof(float));
        if (shrunk) {
            mValues.release();
            mValues.reset(shrunk);
        }
        single = true;
    }

private:
    struct Free {
        void operator()(void* p) const { std::free(p); }
    };
    std::unique_ptr<void, Free> mValues;
};

/// Mixed precision (FitOptions::mixedPrecision) applies when the requested CG step accuracy,
/// as a fraction of the value range, is at least this: float's relative rounding of the matrix
/// entries (6e-8) then stays orders of magnitude below the accuracy asked of the solve.
constexpr double kMixedPrecisionStep = 1e-5;

/// For a lower triangle by rows (@a n rows, starts @a outer, sorted columns @a inner; no row
/// empty): m[x] = the smallest first column of rows x.., m[n] = INT32_MAX. Rows from x on
/// couple only to columns >= m[x].
inline std::vector<int32_t> smallestFirstColumnFrom(size_t n, const int32_t* outer, const int32_t* inner)
{
    std::vector<int32_t> m(n + 1, std::numeric_limits<int32_t>::max());
    for (size_t r = n; r-- > 0;) m[r] = std::min(m[r + 1], inner[outer[r]]);
    return m;
}

/// Incomplete Cholesky of a pruned copy of the matrix: couplings weaker than
/// tau * sqrt(a_ii a_jj) are dropped before factorising, which cuts the factorisation's cost
/// while CG still runs on the unpruned matrix. The factor has no fill-in (IC(0) on the pruned
/// pattern, computed in parallel by levels): it needs a smaller diagonal shift than Eigen's
/// fill-selecting rule on the fit's systems, so CG's stopping estimate (the correction M^-1 r)
/// is nearer the true error. That leaves less solver noise in the control values for the
/// quantiser to code: the procedural sample's model is about a quarter smaller, at the same
/// max error.
class PrunedIncompleteCholesky {
public:
    PrunedIncompleteCholesky() = default;
    void setDropTolerance(double tau) { mTau = tau; }
    /// Factorise the pruned lower triangle of @a A (its kept entries copied column by column,
    /// a counting transpose, in double) in place (incompleteCholesky, in parallel when
    /// @a threaded; a restart refills the pruned values from their float copy, or from @a A
    /// when it is double). Should it break down even with shifts, Jacobi instead:
    /// L = I, S = diag(A)^-1/2. With mixed precision (A.single), the factor's values are then
    /// kept as float, converted in place, for the triangular sweeps, which are serial and bound
    /// by reading the factor.
    void factorise(const LowerMatrix& A, bool threaded)
    {
        if (A.single) factoriseT(A, A.floatValues(), threaded);
        else factoriseT(A, A.values(), threaded);
    }
    /// The last factorisation's shift, attempts and levels.
    const IncompleteCholeskyInfo& info() const { return mInfo; }
    /// The factor L (lower, column-major, diagonal first in each column) and the scaling S of
    /// M = S^-1 L L^T S^-1; the ordering is natural (no permutation).
    /// The factor as compressed columns: size, column starts, row indices and values (double,
    /// or with mixed precision float; the other is null).
    int32_t size() const { return int32_t(mScale.size()); }
    const int32_t* outer() const { return mOuter.data(); }
    const int32_t* inner() const { return mInner.data(); }
    const double* values() const { return mSingle ? nullptr : static_cast<const double*>(mValues.get()); }
    const float* singleValues() const { return mSingle ? static_cast<const float*>(mValues.get()) : nullptr; }
    const Eigen::VectorXd& scaling() const { return mScale; }

private:
    template <typename V> void factoriseT(const LowerMatrix& A, const V* val, bool threaded)
    {
        const int32_t n = A.rows();
        const int32_t* outer = A.outer.data();
        const int32_t* inner = A.inner.data();
        Eigen::VectorXd& d = mRootDiagonal;
        d.resize(n);
        for (int32_t r = 0; r < n; ++r) d[r] = std::sqrt(std::abs(val[outer[r + 1] - 1]));
        const double t = mTau;
        auto keep = [&](int32_t r, int32_t k) {
            const int32_t c = inner[k];
            return c == r || std::abs(val[k]) >= t * d[r] * d[c];
        };
        // Which of A's entries are kept: one bit each, in parallel over fixed chunks of whole
        // words (so no word is shared). The passes below visit only the kept entries.
        const size_t nA = size_t(outer[n]);
        const size_t words = (nA + 63) / 64;
        std::vector<uint64_t> kept(words, 0);
        constexpr size_t kChunkWords = 2048;
        util::forRange((words + kChunkWords - 1) / kChunkWords, threaded, 1, [&](size_t cb, size_t ce) {
            for (size_t ch = cb; ch < ce; ++ch) {
                const int32_t k0 = int32_t(ch * kChunkWords * 64);
                const int32_t k1 = int32_t(std::min(nA, (ch + 1) * kChunkWords * 64));
                for (int32_t r = int32_t(std::upper_bound(outer, outer + n + 1, k0) - outer) - 1; r < n && outer[r] < k1;
                     ++r)
                    for (int32_t k = std::max(outer[r], k0); k < std::min(outer[r + 1], k1); ++k)
                        if (keep(r, k)) kept[size_t(k) >> 6] |= uint64_t(1) << (k & 63);
            }
        });
        auto forKeptIn = [&](int32_t kb, int32_t ke, auto&& f) { // f(entry) for the kept entries in [kb, ke)
            if (kb >= ke) return;
            const size_t w0 = size_t(kb) >> 6, w1 = size_t(ke - 1) >> 6;
            for (size_t w = w0; w <= w1; ++w) {
                uint64_t bits = kept[w];
                if (w == w0) bits &= ~uint64_t(0) << (kb & 63);
                if (w == w1 && (ke & 63)) bits &= ~(~uint64_t(0) << (ke & 63));
                for (; bits; bits &= bits - 1) f(int32_t((w << 6) | size_t(__builtin_ctzll(bits))));
            }
        };
        // Column c of L holds the kept (r, c), r >= c: counted, then filled going down the
        // rows, so each column's rows ascend and its diagonal comes first.
        mOuter.assign(size_t(n) + 1, 0);
        int32_t* start = mOuter.data();
        forKeptIn(0, int32_t(nA), [&](int32_t k) { ++start[inner[k] + 1]; });
        for (int32_t c = 0; c < n; ++c) start[c + 1] += start[c];
        const size_t nnz = size_t(start[n]);
        mInner.assign(nnz, 0);
        mValues.reset(static_cast<double*>(std::malloc(std::max<size_t>(nnz, 1) * sizeof(double))));
        if (!mValues) throw std::bad_alloc();
        double* lv = static_cast<double*>(mValues.get());
        mSingle = false;
        // The pruned copy, in parallel over fixed ranges of columns: a range's columns take the
        // kept entries of the rows that reach into it, going down the rows (rows are sorted, so
        // a row's entries in the range are one run), until the rows (minFirst[r]: the smallest
        // first column of rows r..) start beyond it. Each range writes only its own part of
        // the factor, in the same order whatever the threads.
        const std::vector<int32_t> minFirst = smallestFirstColumnFrom(size_t(n), outer, inner);
        auto fill = [&] {
            constexpr int32_t kRanges = 32;
            util::forRange(size_t(kRanges), threaded, 1, [&](size_t qb, size_t qe) {
                for (size_t q = qb; q < qe; ++q) {
                    const int32_t c0 = int32_t(int64_t(n) * int64_t(q) / kRanges);
                    const int32_t c1 = int32_t(int64_t(n) * int64_t(q + 1) / kRanges);
                    std::vector<int32_t> next(start + c0, start + c1);
                    for (int32_t r = c0; r < n && minFirst[size_t(r)] < c1; ++r) {
                        const int32_t* b = inner + outer[r];
                        const int32_t* e = inner + outer[r + 1];
                        const int32_t kb = int32_t(std::lower_bound(b, e, c0) - inner);
                        const int32_t ke = int32_t(std::lower_bound(inner + kb, e, c1) - inner);
                        forKeptIn(kb, ke, [&](int32_t k) {
                            const int32_t o = next[size_t(inner[k] - c0)]++;
                            mInner[size_t(o)] = r;
                            lv[o] = double(val[k]);
                        });
                    }
                }
            });
        };
        fill();
        // A restart refills the values (the fit's systems restart a few times): when A is
        // float, from a float copy of the pruned values (exact, and parallel), else by filling
        // again.
        std::vector<float> saved;
        if (A.single) {
            std::vector<uint64_t>().swap(kept);
            saved.resize(nnz);
            util::forRange(nnz, threaded, size_t(1) << 16, [&](size_t b, size_t e) {
                for (size_t k = b; k < e; ++k) saved[k] = float(lv[k]);
            });
        }
        auto reload = [&] {
            if (saved.empty()) return fill();
            util::forRange(nnz, threaded, size_t(1) << 16, [&](size_t b, size_t e) {
                for (size_t k = b; k < e; ++k) lv[k] = double(saved[k]);
            });
        };
        if (incompleteCholesky(n, mOuter.data(), mInner.data(), lv, mScale, 1e-3, reload, threaded, &mInfo)) {
            std::vector<float>().swap(saved);
            if (A.single) {
                // In place: float k takes bytes [4k, 4k + 4), which only held doubles before k,
                // already read. The block then shrinks to half (a large block: remapped, not copied).
                for (size_t k = 0; k < nnz; ++k) {
                    const float f = float(lv[k]);
                    std::memcpy(reinterpret_cast<char*>(lv) + 4 * k, &f, sizeof(f));
                }
                void* shrunk = std::realloc(mValues.get(), std::max<size_t>(nnz, 1) * sizeof(float));
                if (shrunk) {
                    mValues.release();
                    mValues.reset(shrunk);
                }
                mSingle = true;
            }
            return;
        }
        mOuter.resize(size_t(n) + 1);
        mInner.resize(size_t(n));
        mValues.reset(static_cast<double*>(std::malloc(std::max<int32_t>(n, 1) * sizeof(double))));
        if (!mValues) throw std::bad_alloc();
        lv = static_cast<double*>(mValues.get());
        for (int32_t j = 0; j < n; ++j) {
            mOuter[size_t(j)] = j;
            mInner[size_t(j)] = j;
            lv[j] = 1.0;
            mScale[j] = mRootDiagonal[j] > 0.0 ? 1.0 / mRootDiagonal[j] : 1.0;
        }
        mOuter[size_t(n)] = n;
    }
    struct Free {
        void operator()(void* p) const { std::free(p); }
    };
    std::vector<int32_t> mOuter, mInner;
    std::unique_ptr<void, Free> mValues; ///< double, or float when mSingle
    bool mSingle = false;
    Eigen::VectorXd mScale, mRootDiagonal;
    double mTau = 0.0;
    IncompleteCholeskyInfo mInfo;
};

/// The normal matrix as CG reads it: its lower triangle, row-major, values in double or
/// (mixed precision) float. Products accumulate in double either way.
struct RowOperator {
    size_t n = 0;
    const int32_t* outer = nullptr;
    const int32_t* inner = nullptr;
    const double* vd = nullptr; ///< double values, or null
    const float* vf = nullptr;  ///< float values when vd is null
    /// Row blocks for the symmetric product: the rows of block s couple only to columns in
    /// blocks s - 1 and s (first column >= the start of block s - 1), so the even blocks can
    /// write their products and mirrored products at once, then the odd ones. Made from the
    /// pattern alone (independent of the thread count).
    std::vector<size_t> blocks;

    explicit RowOperator(const LowerMatrix& A)
        : n(size_t(A.rows())), outer(A.outer.data()), inner(A.inner.data()), vd(A.values())
    {
        // g[x] = the smallest first column of rows >= x; block s + 1 starts at the first row
        // x >= b_s + kMinRows from which on every row's columns are >= b_s.
        constexpr size_t kMinRows = 1024;
        const std::vector<int32_t> g = smallestFirstColumnFrom(n, outer, inner);
        blocks.push_back(0);
        while (blocks.back() < n) {
            size_t x = std::min(n, blocks.back() + kMinRows);
            while (x < n && size_t(g[x]) < blocks.back()) ++x;
            blocks.push_back(x);
        }
    }
    /// The operator of a matrix assembled in float: CG then reads 8 instead of 12 bytes per
    /// non-zero (value and column).
    static RowOperator ofFloat(const LowerMatrix& A)
    {
        RowOperator op(A);
        op.vd = nullptr;
        op.vf = A.floatValues();
        return op;
    }
};

/// Y = A X for several columns at once (see NormalMatrix.cc). @a scratch: the caller's.
void multiplySymmetric(const RowOperator& A, const Eigen::MatrixXd& X, Eigen::MatrixXd& Y,
                       std::vector<double>& scratch, bool threaded);

/// Preconditioned conjugate gradients for the columns of B together (see NormalMatrix.cc).
/// @a cancel (may be empty) is polled once per iteration; when it returns true the solve throws
/// tsvdb::Cancelled.
int solveMultiCG(const RowOperator& A, const PrunedIncompleteCholesky& M, const Eigen::MatrixXd& B, Eigen::MatrixXd& X,
                 double stepTol, int maxIter, bool threaded, const std::function<bool()>& cancel = {});

} // namespace detail
} // namespace fit
} // namespace tsvdb
