// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/math/BSpline.h>

namespace tsvdb {
namespace math {

BasisValue evalCubicBasis(const KnotVector& t, double u)
{
    BasisValue out;
    if (u < t[0] || u > t[4] || t[0] == t[4]) return out;

    // Degree-0 functions N_{i,0}, i = 0..3.
    double n0[4] = {0, 0, 0, 0};
    if (u == t[4]) {
        // Closed right end: the last non-empty span takes the point (left limit).
        for (int i = 3; i >= 0; --i) {
            if (t[i] < t[i + 1]) { n0[i] = 1.0; break; }
        }
    } else {
        for (int i = 0; i < 4; ++i) n0[i] = (t[i] <= u && u < t[i + 1]) ? 1.0 : 0.0;
    }
    auto ratio = [](double num, double den) { return den > 0.0 ? num / den : 0.0; };

    // Degree 1 (i = 0..2) and degree 2 (i = 0..1).
    double n1[3], n2[2];
    for (int i = 0; i < 3; ++i)
        n1[i] = ratio(u - t[i], t[i + 1] - t[i]) * n0[i] +
                ratio(t[i + 2] - u, t[i + 2] - t[i + 1]) * n0[i + 1];
    for (int i = 0; i < 2; ++i)
        n2[i] = ratio(u - t[i], t[i + 2] - t[i]) * n1[i] +
                ratio(t[i + 3] - u, t[i + 3] - t[i + 1]) * n1[i + 1];
    out.value = ratio(u - t[0], t[3] - t[0]) * n2[0] + ratio(t[4] - u, t[4] - t[1]) * n2[1];

    // Derivatives: N'_{i,p} = p/(t_{i+p}-t_i) N_{i,p-1} - p/(t_{i+p+1}-t_{i+1}) N_{i+1,p-1}.
    out.d1 = 3.0 * (ratio(n2[0], t[3] - t[0]) - ratio(n2[1], t[4] - t[1]));
    double dn2[2];
    for (int i = 0; i < 2; ++i)
        dn2[i] = 2.0 * (ratio(n1[i], t[i + 2] - t[i]) - ratio(n1[i + 1], t[i + 3] - t[i + 1]));
    out.d2 = 3.0 * (ratio(dn2[0], t[3] - t[0]) - ratio(dn2[1], t[4] - t[1]));
    return out;
}

namespace {
using Poly = std::array<double, 4>; // power basis in s, degree <= 3

Poly mulLinear(const Poly& p, double c0, double c1) // p * (c0 + c1 s)
{
    Poly r{0, 0, 0, 0};
    for (int k = 0; k < 4; ++k) {
        r[k] += c0 * p[k];
        if (k + 1 < 4) r[k + 1] += c1 * p[k];
    }
    return r;
}
} // namespace

std::array<double, 4> cubicPieceBernstein(const KnotVector& t, double e0, double e1)
{
    const double h = e1 - e0;
    Poly n[4];
    for (int i = 0; i < 4; ++i) {
        const bool inside = t[i] < t[i + 1] && t[i] <= e0 && e1 <= t[i + 1];
        n[i] = {inside ? 1.0 : 0.0, 0, 0, 0};
    }
    // u = e0 + h s; the factor (u - t_i)/(t_{i+p} - t_i) is (e0 - t_i + h s)/(...).
    for (int p = 1; p <= 3; ++p) {
        for (int i = 0; i + p <= 3; ++i) {
            Poly acc{0, 0, 0, 0};
            const double dl = t[i + p] - t[i];
            if (dl > 0.0) {
                Poly a = mulLinear(n[i], (e0 - t[i]) / dl, h / dl);
                for (int k = 0; k < 4; ++k) acc[k] += a[k];
            }
            const double dr = t[i + p + 1] - t[i + 1];
            if (dr > 0.0) {
                Poly b = mulLinear(n[i + 1], (t[i + p + 1] - e0) / dr, -h / dr);
                for (int k = 0; k < 4; ++k) acc[k] += b[k];
            }
            n[i] = acc;
        }
    }
    const Poly& a = n[0];
    return {a[0], a[0] + a[1] / 3.0, a[0] + 2.0 * a[1] / 3.0 + a[2] / 3.0, a[0] + a[1] + a[2] + a[3]};
}

} // namespace math
} // namespace tsvdb
