// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/ShadowGrid.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>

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
    : mOrigin(bounds.lo), mH(st.spacing)
{
    if (!(st.spacing > 0.0)) throw ValueError("shadow grid spacing must be positive");
    Vec3d L = st.lightDir;
    if (!(L.length() > 0.0)) throw ValueError("light direction must be non-zero");
    L.normalize();
    for (int a = 0; a < 3; ++a) {
        const double ext = std::max(0.0, bounds.hi[a] - bounds.lo[a]);
        mDim[a] = int(std::ceil(ext / mH)) + 1;
        if (mDim[a] > 1 << 16) throw ValueError("shadow grid too large (spacing too fine)");
    }
    const size_t npts = size_t(mDim[0]) * size_t(mDim[1]) * size_t(mDim[2]);
    const double diag = (bounds.hi - bounds.lo).length() + mH;
    fitShadowKernel(st.gain, diag, st.terms, mA, mLambda, &mKernelError);
    const size_t K = mA.size();

    // Dominant axis of L, and the two others.
    int ax = 0;
    for (int a = 1; a < 3; ++a)
        if (std::abs(L[a]) > std::abs(L[ax])) ax = a;
    const int u = (ax + 1) % 3, v = (ax + 2) % 3;
    const int nu = mDim[u], nv = mDim[v], nax = mDim[ax];
    const size_t planeSize = size_t(nu) * size_t(nv);
    // One step along L from plane p to the plane nearer the light: parameter delta, and the
    // offset it makes along u and v, in grid units.
    const double delta = mH / std::abs(L[ax]);
    const double du = delta * L[u] / mH, dv = delta * L[v] / mH;
    const int dir = L[ax] > 0 ? 1 : -1; // the light lies toward increasing ax when dir = 1
    std::vector<double> decay(K);
    for (size_t j = 0; j < K; ++j) decay[j] = std::exp(-mLambda[j] * delta);

    // J_j for all grid points (float), stored [plane][v][u] along ax.
    std::vector<float> J(npts * K, 0.0f);
    std::vector<float> dens(planeSize), prevDens(planeSize, 0.0f);
    auto index3 = [&](int p, int iu, int iv) {
        int c[3];
        c[ax] = p;
        c[u] = iu;
        c[v] = iv;
        return (size_t(c[2]) * mDim[1] + size_t(c[1])) * mDim[0] + size_t(c[0]);
    };
    auto bilinear = [&](const float* plane, size_t stride, double fu, double fv) {
        // plane value at fractional (fu, fv), zero outside
        const int iu = int(std::floor(fu)), iv = int(std::floor(fv));
        const double wu = fu - iu, wv = fv - iv;
        double r = 0.0;
        for (int b = 0; b < 2; ++b)
            for (int a2 = 0; a2 < 2; ++a2) {
                const int x = iu + a2, y = iv + b;
                if (x < 0 || y < 0 || x >= nu || y >= nv) continue;
                const double w = (a2 ? wu : 1 - wu) * (b ? wv : 1 - wv);
                if (w != 0.0) r += w * plane[(size_t(y) * size_t(nu) + size_t(x)) * stride];
            }
        return r;
    };
    std::vector<float> prevJ(planeSize * K, 0.0f), curJ(planeSize * K, 0.0f);
    const int first = dir > 0 ? nax - 1 : 0;
    for (int step = 0; step < nax; ++step) {
        const int p = first - dir * step;
        // Densities on plane p.
        util::forRange(size_t(nv), threaded, 1, [&](size_t b, size_t e) {
            std::vector<Vec3d> pts(static_cast<size_t>(nu));
            std::vector<double> d(static_cast<size_t>(nu));
            for (size_t iv = b; iv < e; ++iv) {
                for (int iu = 0; iu < nu; ++iu) {
                    Vec3d x;
                    x[ax] = mOrigin[ax] + p * mH;
                    x[u] = mOrigin[u] + iu * mH;
                    x[v] = mOrigin[v] + double(iv) * mH;
                    pts[size_t(iu)] = x;
                }
                density(pts.data(), size_t(nu), d.data());
                for (int iu = 0; iu < nu; ++iu) {
                    const double di = d[size_t(iu)];
                    dens[iv * size_t(nu) + size_t(iu)] = di >= st.cutoff && std::isfinite(di) ? float(di) : 0.0f;
                }
            }
        });
        // Recursion from the previous (nearer the light) plane.
        const bool havePrev = step > 0;
        util::forRange(size_t(nv), threaded, 4, [&](size_t b, size_t e) {
            for (size_t iv = b; iv < e; ++iv)
                for (int iu = 0; iu < nu; ++iu) {
                    const size_t q = iv * size_t(nu) + size_t(iu);
                    const double d0 = dens[q];
                    double dq = 0.0;
                    const double fu = iu + du, fv = double(iv) + dv;
                    if (havePrev) dq = bilinear(prevDens.data(), 1, fu, fv);
                    for (size_t j = 0; j < K; ++j) {
                        const double jq = havePrev ? bilinear(prevJ.data() + j, K, fu, fv) : 0.0;
                        const double val = 0.5 * delta * (d0 + decay[j] * dq) + decay[j] * jq;
                        curJ[q * K + j] = float(val);
                    }
                }
        });
        for (int iv = 0; iv < nv; ++iv)
            for (int iu = 0; iu < nu; ++iu) {
                const size_t q = size_t(iv) * size_t(nu) + size_t(iu);
                const size_t g = index3(p, iu, iv);
                for (size_t j = 0; j < K; ++j) J[g * K + j] = curJ[q * K + j];
            }
        std::swap(prevJ, curJ);
        std::swap(prevDens, dens);
    }

    // tau(x) = sum_j a_j exp(-lambda_j s0) J_j(x + s0 L), J trilinear.
    mTau.assign(npts, 0.0f);
    std::vector<double> coef(K);
    for (size_t j = 0; j < K; ++j) coef[j] = mA[j] * std::exp(-mLambda[j] * st.offset);
    const Vec3d shift = L * (st.offset / mH);
    util::forRange(size_t(mDim[2]), threaded, 1, [&](size_t b, size_t e) {
        for (size_t k = b; k < e; ++k)
            for (int jy = 0; jy < mDim[1]; ++jy)
                for (int ix = 0; ix < mDim[0]; ++ix) {
                    const double f[3] = {ix + shift[0], jy + shift[1], double(k) + shift[2]};
                    int i0[3];
                    double w[3];
                    for (int a = 0; a < 3; ++a) {
                        i0[a] = int(std::floor(f[a]));
                        w[a] = f[a] - i0[a];
                    }
                    double tau = 0.0;
                    for (int c = 0; c < 8; ++c) {
                        int g[3];
                        double wt = 1.0;
                        bool in = true;
                        for (int a = 0; a < 3; ++a) {
                            const int bit = (c >> a) & 1;
                            g[a] = i0[a] + bit;
                            wt *= bit ? w[a] : 1.0 - w[a];
                            in = in && g[a] >= 0 && g[a] < mDim[a];
                        }
                        if (!in || wt == 0.0) continue;
                        const size_t gi = (size_t(g[2]) * mDim[1] + size_t(g[1])) * mDim[0] + size_t(g[0]);
                        double s = 0.0;
                        for (size_t j = 0; j < K; ++j) s += coef[j] * J[gi * K + j];
                        tau += wt * s;
                    }
                    mTau[(k * size_t(mDim[1]) + size_t(jy)) * mDim[0] + size_t(ix)] = float(std::max(0.0, tau));
                }
    });
}

double ShadowGrid::opticalDepth(const Vec3d& p) const
{
    double f[3];
    int i0[3];
    for (int a = 0; a < 3; ++a) {
        f[a] = (p[a] - mOrigin[a]) / mH;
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
