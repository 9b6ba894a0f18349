// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/ShadowGrid.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>
#include <limits>

namespace tsvdb {
namespace render {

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
    std::vector<double> decay(K), coef(K);
    for (size_t j = 0; j < K; ++j) {
        decay[j] = std::exp(-mLambda[j] * mH);
        coef[j] = mA[j] * std::exp(-mLambda[j] * st.offset);
    }
    const int nw = mDim[2];
    const double shift = st.offset / mH; // in grid steps along W
    mTau.assign(npts, 0.0f);
    // Each column along W is a straight shadow ray: its exponential moments obey an exact
    // one-step recursion toward the light; no interpolation across columns, no diffusion.
    const size_t ncol = size_t(mDim[0]) * size_t(mDim[1]);
    util::forRange(ncol, threaded, 16, [&](size_t b, size_t e) {
        std::vector<Vec3d> pts(static_cast<size_t>(nw));
        std::vector<double> d(static_cast<size_t>(nw)), tau(static_cast<size_t>(nw));
        std::vector<double> J(static_cast<size_t>(nw) * K);
        for (size_t col = b; col < e; ++col) {
            const int i = int(col % size_t(mDim[0])), jv = int(col / size_t(mDim[0]));
            const Vec3d base = mAxis[0] * (mLo[0] + i * mH) + mAxis[1] * (mLo[1] + jv * mH);
            for (int k = 0; k < nw; ++k) pts[size_t(k)] = base + mAxis[2] * (mLo[2] + k * mH);
            density(pts.data(), size_t(nw), d.data());
            bool any = false;
            for (double& v : d) {
                v = (v >= st.cutoff && std::isfinite(v)) ? v : 0.0;
                any = any || v > 0.0;
            }
            if (!any) continue;
            for (size_t j = 0; j < K; ++j) J[size_t(nw - 1) * K + j] = 0.0;
            for (int k = nw - 2; k >= 0; --k)
                for (size_t j = 0; j < K; ++j)
                    J[size_t(k) * K + j] = 0.5 * mH * (d[size_t(k)] + decay[j] * d[size_t(k) + 1]) +
                                           decay[j] * J[size_t(k + 1) * K + j];
            // tau(k) = sum_j coef_j J_j(k + shift), linear along the column, 0 past its end.
            for (int k = 0; k < nw; ++k) {
                const double f = k + shift;
                const int k0 = int(std::floor(f));
                const double w = f - k0;
                double t = 0.0;
                for (int q = 0; q < 2; ++q) {
                    const int kk = k0 + q;
                    const double wt = q ? w : 1.0 - w;
                    if (kk < 0 || kk >= nw || wt == 0.0) continue;
                    double s = 0.0;
                    for (size_t j = 0; j < K; ++j) s += coef[j] * J[size_t(kk) * K + j];
                    t += wt * s;
                }
                mTau[(size_t(k) * size_t(mDim[1]) + size_t(jv)) * size_t(mDim[0]) + size_t(i)] = float(std::max(0.0, t));
            }
        }
    });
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
