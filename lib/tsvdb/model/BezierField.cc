// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/BezierField.h>

#include <tsvdb/math/BSpline.h>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <cmath>

namespace tsvdb {
namespace model {

namespace {

// Accumulate the tricubic Bernstein coefficients of element e. w: 64 doubles (denominator),
// n: channels x 64 (numerators); either may be null.
void extractElement(const lattice::TLattice& lat, size_t e, const double* control, int channels,
                    double* w, double* n)
{
    const lattice::IntBox& eb = lat.elementBox(e);
    if (w) std::fill(w, w + 64, 0.0);
    if (n) std::fill(n, n + 64 * channels, 0.0);
    for (const uint32_t* it = lat.elementAnchorsBegin(e); it != lat.elementAnchorsEnd(e); ++it) {
        const lattice::Anchor& an = lat.anchors()[*it];
        std::array<double, 4> b[3];
        for (int ax = 0; ax < 3; ++ax)
            b[ax] = math::cubicPieceBernstein(lattice::toDouble(an.knots[ax]), eb.lo[ax], eb.hi[ax]);
        double t[64];
        for (int k = 0; k < 4; ++k)
            for (int j = 0; j < 4; ++j) {
                const double vw = b[1][j] * b[2][k];
                for (int i = 0; i < 4; ++i) t[i + 4 * j + 16 * k] = b[0][i] * vw;
            }
        if (w)
            for (int q = 0; q < 64; ++q) w[q] += t[q];
        if (n)
            for (int c = 0; c < channels; ++c) {
                const double p = control[size_t(*it) * channels + c];
                double* nc = n + 64 * c;
                for (int q = 0; q < 64; ++q) nc[q] += p * t[q];
            }
    }
}

bool isUnity(const double* w)
{
    for (int q = 0; q < 64; ++q)
        if (std::abs(w[q] - 1.0) > 1e-13) return false;
    return true;
}

// Sum_{ijk} c_ijk Bx_d(i) By_e(j) Bz_f(k) for all d+e+f <= Order.
// out: 0 v, 1 x, 2 y, 3 z, 4 xx, 5 yy, 6 zz, 7 xy, 8 xz, 9 yz (derivatives in local s).
template <int Order>
inline void contract(const double* c, const double (&bx)[3][4], const double (&by)[3][4],
                     const double (&bz)[3][4], double* out)
{
    double tx[Order + 1][16];
    for (int d = 0; d <= Order; ++d)
        for (int jk = 0; jk < 16; ++jk) {
            const double* r = c + 4 * jk;
            tx[d][jk] = r[0] * bx[d][0] + r[1] * bx[d][1] + r[2] * bx[d][2] + r[3] * bx[d][3];
        }
    double ty[Order + 1][Order + 1][4];
    for (int d = 0; d <= Order; ++d)
        for (int e = 0; d + e <= Order; ++e)
            for (int k = 0; k < 4; ++k) {
                const double* r = tx[d] + 4 * k;
                ty[d][e][k] = r[0] * by[e][0] + r[1] * by[e][1] + r[2] * by[e][2] + r[3] * by[e][3];
            }
    auto z = [&](int d, int e, int f) {
        const double* r = ty[d][e];
        return r[0] * bz[f][0] + r[1] * bz[f][1] + r[2] * bz[f][2] + r[3] * bz[f][3];
    };
    out[0] = z(0, 0, 0);
    if (Order >= 1) {
        out[1] = z(1, 0, 0);
        out[2] = z(0, 1, 0);
        out[3] = z(0, 0, 1);
    }
    if (Order >= 2) {
        out[4] = z(2, 0, 0);
        out[5] = z(0, 2, 0);
        out[6] = z(0, 0, 2);
        out[7] = z(1, 1, 0);
        out[8] = z(1, 0, 1);
        out[9] = z(0, 1, 1);
    }
}

template <int Order>
void evalElement(const double* coeffs, int channels, bool rational, const double (&bx)[3][4],
                 const double (&by)[3][4], const double (&bz)[3][4], const double inv[3],
                 EvalResult& out)
{
    // Local-parameter derivatives -> index-space derivatives.
    auto scale = [&](double* r) {
        if (Order >= 1) {
            r[1] *= inv[0];
            r[2] *= inv[1];
            r[3] *= inv[2];
        }
        if (Order >= 2) {
            r[4] *= inv[0] * inv[0];
            r[5] *= inv[1] * inv[1];
            r[6] *= inv[2] * inv[2];
            r[7] *= inv[0] * inv[1];
            r[8] *= inv[0] * inv[2];
            r[9] *= inv[1] * inv[2];
        }
    };
    double w[10] = {1, 0, 0, 0, 0, 0, 0, 0, 0, 0};
    if (rational) {
        contract<Order>(coeffs + 64 * channels, bx, by, bz, w);
        scale(w);
    }
    for (int c = 0; c < channels; ++c) {
        double r[10];
        contract<Order>(coeffs + 64 * c, bx, by, bz, r);
        scale(r);
        if (!rational) {
            out.value[c] = r[0];
            if (Order >= 1)
                for (int a = 0; a < 3; ++a) out.grad[c][a] = r[1 + a];
            if (Order >= 2)
                for (int h = 0; h < 6; ++h) out.hess[c][h] = r[4 + h];
            continue;
        }
        // Quotient rule for M = N / W.
        const double iw = 1.0 / w[0];
        const double m = r[0] * iw;
        out.value[c] = m;
        if (Order >= 1) {
            double g[3];
            for (int a = 0; a < 3; ++a) g[a] = out.grad[c][a] = (r[1 + a] - m * w[1 + a]) * iw;
            if (Order >= 2) {
                static const int ha[6] = {0, 1, 2, 0, 0, 1}, hb[6] = {0, 1, 2, 1, 2, 2};
                for (int h = 0; h < 6; ++h)
                    out.hess[c][h] = (r[4 + h] - m * w[4 + h] - g[ha[h]] * w[1 + hb[h]] -
                                      g[hb[h]] * w[1 + ha[h]]) * iw;
            }
        }
    }
}

} // namespace

void BezierField::build(std::shared_ptr<const lattice::TLattice> lat, const double* control,
                        int channels, bool threaded)
{
    mLattice = std::move(lat);
    mChannels = channels;
    const size_t ne = mLattice->elementCount();
    std::vector<uint8_t> rational(ne, 0);
    auto flagRange = [&](size_t b, size_t e) {
        double w[64];
        for (size_t i = b; i < e; ++i) {
            extractElement(*mLattice, i, control, channels, w, nullptr);
            rational[i] = isUnity(w) ? 0 : 1;
        }
    };
    if (threaded)
        tbb::parallel_for(tbb::blocked_range<size_t>(0, ne, 256),
                          [&](const tbb::blocked_range<size_t>& r) { flagRange(r.begin(), r.end()); });
    else
        flagRange(0, ne);

    mOffsets.assign(ne + 1, 0);
    for (size_t i = 0; i < ne; ++i)
        mOffsets[i + 1] = mOffsets[i] + uint64_t(channels + rational[i]) * 64;
    mCoeffs.assign(mOffsets[ne], 0.0);
    auto fillRange = [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i) {
            double* dst = mCoeffs.data() + mOffsets[i];
            extractElement(*mLattice, i, control, channels, rational[i] ? dst + 64 * channels : nullptr,
                           dst);
        }
    };
    if (threaded)
        tbb::parallel_for(tbb::blocked_range<size_t>(0, ne, 256),
                          [&](const tbb::blocked_range<size_t>& r) { fillRange(r.begin(), r.end()); });
    else
        fillRange(0, ne);
}

size_t BezierField::rationalElementCount() const
{
    size_t n = 0;
    for (size_t e = 0; e < elementCount(); ++e) n += isRational(e) ? 1 : 0;
    return n;
}

bool BezierField::eval(const Vec3d& p, int order, EvalResult& out) const
{
    const int32_t cell = mLattice->cellAt(p);
    if (cell < 0) return false;
    const uint32_t e = mLattice->elementInCell(size_t(cell), p);
    const lattice::IntBox& eb = mLattice->elementBox(e);
    double bx[3][4], by[3][4], bz[3][4], inv[3];
    double* b[3][3] = {{bx[0], bx[1], bx[2]}, {by[0], by[1], by[2]}, {bz[0], bz[1], bz[2]}};
    for (int a = 0; a < 3; ++a) {
        inv[a] = 1.0 / double(eb.hi[a] - eb.lo[a]);
        const double s = (p[a] - eb.lo[a]) * inv[a];
        math::bernstein3(s, b[a][0], order >= 1 ? b[a][1] : nullptr, order >= 2 ? b[a][2] : nullptr);
    }
    const double* coeffs = mCoeffs.data() + mOffsets[e];
    const bool rational = isRational(e);
    switch (order) {
    case 0: evalElement<0>(coeffs, mChannels, rational, bx, by, bz, inv, out); break;
    case 1: evalElement<1>(coeffs, mChannels, rational, bx, by, bz, inv, out); break;
    default: evalElement<2>(coeffs, mChannels, rational, bx, by, bz, inv, out); break;
    }
    return true;
}

double BezierField::basisSum(const Vec3d& p) const
{
    const int32_t cell = mLattice->cellAt(p);
    if (cell < 0) return 0.0;
    const uint32_t e = mLattice->elementInCell(size_t(cell), p);
    if (!isRational(e)) return 1.0;
    const lattice::IntBox& eb = mLattice->elementBox(e);
    double bx[3][4], by[3][4], bz[3][4];
    double* b[3] = {bx[0], by[0], bz[0]};
    for (int a = 0; a < 3; ++a)
        math::bernstein3((p[a] - eb.lo[a]) / double(eb.hi[a] - eb.lo[a]), b[a], nullptr, nullptr);
    double r[10];
    contract<0>(mCoeffs.data() + mOffsets[e] + 64 * mChannels, bx, by, bz, r);
    return r[0];
}

} // namespace model
} // namespace tsvdb
