// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/ShadowGrid.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <Eigen/Dense>

#include <algorithm>
#include <atomic>
#include <mutex>
#include <cmath>
#include <limits>

namespace tsvdb {
namespace render {

struct ShadowGrid::Columns {
    static constexpr size_t kLocks = 256; ///< striped column locks (lazy mode)
    DensityFn density;
    double cutoff = 0.0, shift = 0.0;
    int window = 2;
    std::vector<double> decay, coef;
    std::unique_ptr<std::atomic<int32_t>[]> from; ///< per column: lowest computed level
    std::vector<double> J;                        ///< per column: window x K moments from there up
    std::vector<double> d;                        ///< per column: density at its lowest level
    std::unique_ptr<std::mutex[]> locks;          ///< null when eager
    std::atomic<size_t> evaluated{0};
};

void fitShadowKernel(double gain, double smax, int terms, std::vector<double>& a,
                     std::vector<double>& lambda, double* maxError)
{
    a.clear();
    lambda.clear();
    smax = std::max(smax, 1.0);
    if (!(gain > 0.0)) { // w = 1: one exponential of rate 0 is exact
        a.push_back(1.0);
        lambda.push_back(0.0);
        if (maxError) *maxError = 0.0;
        return;
    }
    terms = std::max(terms, 2);
    // Rates spaced geometrically from 1/smax (the slow tail) to 8 gain (the fast head).
    const double lmin = 1.0 / smax, lmax = 8.0 * gain;
    for (int j = 0; j < terms; ++j)
        lambda.push_back(lmin * std::pow(lmax / lmin, double(j) / double(terms - 1)));
    // Fit points: dense near 0 where w changes fastest, geometric out to smax.
    std::vector<double> s;
    const double knee = std::min(smax, 10.0 / gain);
    for (int i = 0; i <= 200; ++i) s.push_back(knee * i / 200.0);
    for (int i = 1; i <= 400 && knee < smax; ++i) s.push_back(knee * std::pow(smax / knee, i / 400.0));
    Eigen::MatrixXd A(s.size(), terms);
    Eigen::VectorXd w(s.size());
    for (size_t i = 0; i < s.size(); ++i) {
        w[Eigen::Index(i)] = 1.0 / (1.0 + gain * s[i]);
        for (int j = 0; j < terms; ++j) A(Eigen::Index(i), j) = std::exp(-lambda[size_t(j)] * s[i]);
    }
    const Eigen::VectorXd x = A.colPivHouseholderQr().solve(w);
    for (int j = 0; j < terms; ++j) a.push_back(x[j]);
    if (maxError) *maxError = (A * x - w).cwiseAbs().maxCoeff();
}

ShadowGrid::ShadowGrid(const Box& bounds, const ShadowSettings& st, const DensityFn& density,
                       bool threaded)
    : mH(st.spacing)
{
    if (!(st.spacing > 0.0)) throw ValueError("shadow grid spacing must be positive");
    Vec3d L = st.lightDir;
    if (!(L.length() > 0.0)) throw ValueError("light direction must be non-zero");
    L.normalize();
    // Light-space axes: W toward the light, U and V across it.
    mAxis[2] = L;
    const Vec3d helper = std::abs(L[0]) < 0.9 ? Vec3d(1, 0, 0) : Vec3d(0, 1, 0);
    mAxis[0] = helper.cross(L).unitSafe();
    mAxis[1] = L.cross(mAxis[0]).unitSafe();
    double lo[3], hi[3];
    for (int a = 0; a < 3; ++a) {
        lo[a] = std::numeric_limits<double>::max();
        hi[a] = -lo[a];
    }
    for (int c = 0; c < 8; ++c) {
        const Vec3d corner(c & 1 ? bounds.hi[0] : bounds.lo[0], c & 2 ? bounds.hi[1] : bounds.lo[1],
                           c & 4 ? bounds.hi[2] : bounds.lo[2]);
        for (int a = 0; a < 3; ++a) {
            lo[a] = std::min(lo[a], corner.dot(mAxis[a]));
            hi[a] = std::max(hi[a], corner.dot(mAxis[a]));
        }
    }
    size_t npts = 1;
    for (int a = 0; a < 3; ++a) {
        mLo[a] = lo[a];
        mDim[a] = int(std::ceil(std::max(0.0, hi[a] - lo[a]) / mH)) + 1;
        if (mDim[a] > 1 << 15) throw ValueError("shadow grid too large (spacing too fine)");
        npts *= size_t(mDim[a]);
    }
    if (npts > (size_t(1) << 31)) throw ValueError("shadow grid too large (spacing too fine)");
    const double diag = (bounds.hi - bounds.lo).length() + mH;
    fitShadowKernel(st.gain, diag, st.terms, mA, mLambda, &mKernelError);
    const size_t K = mA.size();
    mCols.reset(new Columns);
    Columns& cs = *mCols;
    cs.density = density;
    cs.cutoff = st.cutoff;
    cs.shift = st.offset / mH; // in grid steps along W
    cs.window = int(std::floor(std::max(0.0, cs.shift))) + 2;
    cs.decay.resize(K);
    cs.coef.resize(K);
    for (size_t j = 0; j < K; ++j) {
        cs.decay[j] = std::exp(-mLambda[j] * mH);
        cs.coef[j] = mA[j] * std::exp(-mLambda[j] * st.offset);
    }
    mPoints = npts;
    mTau.reset(new float[npts]); // uninitialised: every level is written before it is read
    const size_t ncol = size_t(mDim[0]) * size_t(mDim[1]);
    cs.from.reset(new std::atomic<int32_t>[ncol]);
    for (size_t c = 0; c < ncol; ++c) cs.from[c].store(mDim[2], std::memory_order_relaxed);
    cs.J.assign(ncol * size_t(cs.window) * K, 0.0);
    cs.d.assign(ncol, 0.0);
    if (st.lazy) {
        cs.locks.reset(new std::mutex[Columns::kLocks]);
        return;
    }
    util::forRange(ncol, threaded, 16, [&](size_t b, size_t e) {
        for (size_t col = b; col < e; ++col) extendColumn(col, 0);
    });
}

ShadowGrid::~ShadowGrid() = default;

size_t ShadowGrid::evaluatedPointCount() const { return mCols->evaluated.load(std::memory_order_relaxed); }

void ShadowGrid::extendColumn(size_t col, int kt) const
{
    // Each column along W is a straight shadow ray: its exponential moments obey an exact
    // one-step recursion toward the light; no interpolation across columns, no diffusion.
    // Levels count up toward the light; a column is computed from its top (level nw - 1)
    // downward, and the moments J of the lowest `window` levels and the density of the lowest
    // are kept, so that a later extension continues the same recursion (same values).
    Columns& cs = *mCols;
    const int nw = mDim[2];
    const int from = cs.from[col].load(std::memory_order_relaxed);
    if (cs.shift < 0.0) kt = 0; // tau(k) would read levels below k: compute all at once
    if (kt >= from) return;
    kt = kt / 8 * 8; // in blocks of eight levels: fewer extensions, and what gets computed
                     // depends only on the levels looked up, not on their order
    const size_t K = mA.size();
    const int W = cs.window;
    const int top = std::min(nw - 1, from + W - 1); // stored levels: from .. top
    const size_t n = size_t(top - kt + 1);
    std::vector<double> d(n, 0.0), J(n * K, 0.0);
    double* stored = cs.J.data() + col * size_t(W) * K;
    for (int k = from; k <= top; ++k)
        for (size_t j = 0; j < K; ++j) J[size_t(k - kt) * K + j] = stored[size_t(k - from) * K + j];
    if (from < nw) d[size_t(from - kt)] = cs.d[col];
    // Densities of the new levels, thresholded as in the model's renderer.
    const int i = int(col % size_t(mDim[0])), jv = int(col / size_t(mDim[0]));
    const Vec3d base = mAxis[0] * (mLo[0] + i * mH) + mAxis[1] * (mLo[1] + jv * mH);
    const size_t m = size_t(from - kt);
    std::vector<Vec3d> pts(m);
    for (int k = kt; k < from; ++k) pts[size_t(k - kt)] = base + mAxis[2] * (mLo[2] + k * mH);
    cs.density(pts.data(), m, d.data());
    for (size_t q = 0; q < m; ++q) d[q] = (d[q] >= cs.cutoff && std::isfinite(d[q])) ? d[q] : 0.0;
    for (int k = from - 1; k >= kt; --k) {
        const size_t L = size_t(k - kt);
        for (size_t j = 0; j < K; ++j)
            J[L * K + j] = k == nw - 1 ? 0.0
                                       : 0.5 * mH * (d[L] + cs.decay[j] * d[L + 1]) + cs.decay[j] * J[(L + 1) * K + j];
    }
    // tau(k) = sum_j coef_j J_j(k + shift), linear along the column, 0 past its end.
    for (int k = kt; k < from; ++k) {
        const double f = k + cs.shift;
        const int k0 = int(std::floor(f));
        const double w = f - k0;
        double t = 0.0;
        for (int q = 0; q < 2; ++q) {
            const int kk = k0 + q;
            const double wt = q ? w : 1.0 - w;
            if (kk < 0 || kk >= nw || wt == 0.0) continue;
            double sum = 0.0;
            for (size_t j = 0; j < K; ++j) sum += cs.coef[j] * J[size_t(kk - kt) * K + j];
            t += wt * sum;
        }
        mTau[index(col, k)] = float(std::max(0.0, t));
    }
    for (int k = kt; k <= std::min(nw - 1, kt + W - 1); ++k)
        for (size_t j = 0; j < K; ++j) stored[size_t(k - kt) * K + j] = J[size_t(k - kt) * K + j];
    cs.d[col] = d[0];
    cs.evaluated.fetch_add(m, std::memory_order_relaxed);
    cs.from[col].store(kt, std::memory_order_release);
}

void ShadowGrid::ensureColumn(size_t col, int k) const
{
    Columns& cs = *mCols;
    if (cs.from[col].load(std::memory_order_acquire) <= k) return;
    std::lock_guard<std::mutex> lock(cs.locks[col % Columns::kLocks]);
    extendColumn(col, k);
}

double ShadowGrid::opticalDepth(const Vec3d& p) const
{
    double f[3];
    int i0[3];
    for (int a = 0; a < 3; ++a) {
        f[a] = (p.dot(mAxis[a]) - mLo[a]) / mH;
        if (!(f[a] >= 0.0 && f[a] <= mDim[a] - 1)) return 0.0;
        i0[a] = std::min(int(f[a]), std::max(mDim[a] - 2, 0));
        f[a] -= i0[a];
    }
    if (mCols->locks) // lazy: the four columns of the lookup, down to its lower level
        for (int dy = 0; dy < 2; ++dy)
            for (int dx = 0; dx < 2; ++dx)
                ensureColumn(size_t(std::min(i0[0] + dx, mDim[0] - 1)) +
                                 size_t(mDim[0]) * size_t(std::min(i0[1] + dy, mDim[1] - 1)),
                             i0[2]);
    auto get = [&](int dx, int dy, int dz) {
        const int x = std::min(i0[0] + dx, mDim[0] - 1), y = std::min(i0[1] + dy, mDim[1] - 1),
                  z = std::min(i0[2] + dz, mDim[2] - 1);
        return double(at(x, y, z));
    };
    const double c00 = get(0, 0, 0) * (1 - f[0]) + get(1, 0, 0) * f[0];
    const double c10 = get(0, 1, 0) * (1 - f[0]) + get(1, 1, 0) * f[0];
    const double c01 = get(0, 0, 1) * (1 - f[0]) + get(1, 0, 1) * f[0];
    const double c11 = get(0, 1, 1) * (1 - f[0]) + get(1, 1, 1) * f[0];
    const double c0 = c00 * (1 - f[1]) + c10 * f[1];
    const double c1 = c01 * (1 - f[1]) + c11 * f[1];
    return c0 * (1 - f[2]) + c1 * f[2];
}

} // namespace render
} // namespace tsvdb
