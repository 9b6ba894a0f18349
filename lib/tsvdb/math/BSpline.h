// SPDX-License-Identifier: Apache-2.0
/// @file BSpline.h
/// @brief Cubic B-spline basis functions on a local knot vector t0..t4 (METHOD.md section 4).
///
/// A T-spline blending function is the product of three such functions, one per axis. Two
/// forms are provided: point evaluation by the Cox-de Boor recursion (values and first and
/// second derivatives), and extraction of the cubic piece over one knot span as Bernstein
/// coefficients, which is what fast (Bezier-element) evaluation is built from.
#pragma once

#include <algorithm>
#include <array>
#include <cstdint>
#include <type_traits>
#include <vector>

namespace tsvdb {
namespace math {

/// Local knot vector of one cubic basis function: t[0] <= ... <= t[4].
using KnotVector = std::array<double, 5>;

/// Value and derivatives of a cubic basis function at one point.
struct BasisValue {
    double value = 0.0;
    double d1 = 0.0; ///< first derivative
    double d2 = 0.0; ///< second derivative
};

/// @brief Cox-de Boor evaluation of the cubic B-spline with knots @a t at @a u.
/// @details Spans are half-open [t_i, t_{i+1}), except that u == t4 is taken as the left
/// limit (the right end of a clamped domain is closed). 0/0 := 0. Outside [t0, t4] the
/// result is zero.
BasisValue evalCubicBasis(const KnotVector& t, double u);

/// @brief Bernstein coefficients of the basis function restricted to [e0, e1].
/// @details [e0, e1] must not be crossed by any knot (it lies inside one span, or outside the
/// support, in which case all four coefficients are zero). The polynomial piece is obtained
/// by running the Cox-de Boor recursion on polynomials in the local parameter
/// s = (u - e0) / (e1 - e0), then converting from the power to the Bernstein basis.
std::array<double, 4> cubicPieceBernstein(const KnotVector& t, double e0, double e1);

/// cubicPieceBernstein for integer knots, through a table keyed by the knots relative to e0.
/// The piece depends only on that pattern, bit for bit: the recursion uses only differences
/// of the knots and ends, which are exact for integers. Octree lattices repeat a few hundred
/// relative patterns, so a small table (one per thread; not thread-safe) replaces most
/// Cox-de Boor runs, and its contents never change a result.
class CubicPieceCache {
public:
    CubicPieceCache() : mTable(kSize) {}
    const std::array<double, 4>& piece(const std::array<int32_t, 5>& k, int32_t e0, int32_t e1)
    {
        const int32_t key[6] = {k[0] - e0, k[1] - e0, k[2] - e0, k[3] - e0, k[4] - e0, e1 - e0};
        uint64_t h = 1469598103934665603ull;
        for (int32_t v : key) h = (h ^ uint32_t(v)) * 1099511628211ull;
        Entry& en = mTable[size_t(h ^ (h >> 31)) & (kSize - 1)];
        if (!en.used || !std::equal(key, key + 6, en.key)) {
            en.piece = cubicPieceBernstein({double(k[0]), double(k[1]), double(k[2]), double(k[3]), double(k[4])},
                                           double(e0), double(e1));
            std::copy(key, key + 6, en.key);
            en.used = true;
        }
        return en.piece;
    }

private:
    static constexpr size_t kSize = 4096; // power of two
    struct Entry {
        int32_t key[6];
        bool used = false;
        std::array<double, 4> piece;
    };
    std::vector<Entry> mTable;
};

/// Cubic Bernstein basis B_i(s), i = 0..3, and its first and second derivatives in s,
/// computed in double and stored as T value by value (converting a double array afterwards
/// compiles to scalar stores reloaded as pairs, which stall on store forwarding, a large
/// share of an evaluation's time).
template <typename T>
inline void bernstein3(double s, T b[4], typename std::common_type<T>::type db[4],
                       typename std::common_type<T>::type ddb[4]) // T from b alone
{
    const double r = 1.0 - s;
    b[0] = T(r * r * r);
    b[1] = T(3.0 * s * r * r);
    b[2] = T(3.0 * s * s * r);
    b[3] = T(s * s * s);
    if (db) {
        db[0] = T(-3.0 * r * r);
        db[1] = T(3.0 * r * r - 6.0 * s * r);
        db[2] = T(6.0 * s * r - 3.0 * s * s);
        db[3] = T(3.0 * s * s);
    }
    if (ddb) {
        ddb[0] = T(6.0 * r);
        ddb[1] = T(18.0 * s - 12.0);
        ddb[2] = T(6.0 - 18.0 * s);
        ddb[3] = T(6.0 * s);
    }
}

} // namespace math
} // namespace tsvdb
