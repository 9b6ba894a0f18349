// SPDX-License-Identifier: Apache-2.0
/// @file TestUtil.h
/// @brief Shared helpers for unit tests: random lattices and a brute-force T-spline evaluator
/// that sums Cox-de Boor products over every anchor (independent of Bezier extraction).
#pragma once

#include <tsvdb/lattice/TLattice.h>
#include <tsvdb/math/BSpline.h>

#include <random>
#include <vector>

namespace tsvdb {
namespace test {

using lattice::Coord;
using lattice::TLattice;
using lattice::Vec3d;

/// Lattice with @a splits random leaf splits (only leaves larger than minSize are split).
inline TLattice randomLattice(std::mt19937_64& rng, const Coord& origin, int rootSize,
                              const Coord& counts, int splits, int minSize = 1)
{
    TLattice lat(origin, rootSize, counts);
    for (int s = 0; s < splits; ++s) {
        std::vector<int32_t> leaves;
        for (size_t n = 0; n < lat.nodes().size(); ++n)
            if (lat.nodes()[n].isLeaf() && lat.nodes()[n].size > minSize) leaves.push_back(int32_t(n));
        if (leaves.empty()) break;
        lat.split(leaves[std::uniform_int_distribution<size_t>(0, leaves.size() - 1)(rng)]);
    }
    lat.build();
    return lat;
}

/// The same octree as @a lat, not built (to build it another way).
inline TLattice unbuiltCopy(const TLattice& lat)
{
    TLattice u(lat.origin(), lat.rootSize(), lat.rootCounts());
    u.setStructureBits(lat.structureBits());
    return u;
}

inline Vec3d randomPoint(std::mt19937_64& rng, const lattice::IntBox& box)
{
    Vec3d p;
    for (int a = 0; a < 3; ++a)
        p[a] = std::uniform_real_distribution<double>(box.lo[a], box.hi[a])(rng);
    return p;
}

/// Brute force: numerator sum_a p_a B_a(x) per channel and denominator sum_a B_a(x), with
/// first and second derivatives, over all anchors of the lattice.
struct BruteSums {
    double w[10] = {};     ///< v, x, y, z, xx, yy, zz, xy, xz, yz
    double n[3][10] = {};
};

inline BruteSums bruteSums(const TLattice& lat, const std::vector<double>& control, int channels,
                           const Vec3d& p)
{
    BruteSums s;
    for (size_t a = 0; a < lat.anchorCount(); ++a) {
        const auto& an = lat.anchors()[a];
        math::BasisValue b[3];
        bool zero = false;
        for (int ax = 0; ax < 3 && !zero; ++ax) {
            b[ax] = math::evalCubicBasis(lattice::toDouble(an.knots[ax]), p[ax]);
            zero = b[ax].value == 0.0 && b[ax].d1 == 0.0 && b[ax].d2 == 0.0;
        }
        if (zero) continue;
        const double t[10] = {
            b[0].value * b[1].value * b[2].value, b[0].d1 * b[1].value * b[2].value,
            b[0].value * b[1].d1 * b[2].value,    b[0].value * b[1].value * b[2].d1,
            b[0].d2 * b[1].value * b[2].value,    b[0].value * b[1].d2 * b[2].value,
            b[0].value * b[1].value * b[2].d2,    b[0].d1 * b[1].d1 * b[2].value,
            b[0].d1 * b[1].value * b[2].d1,       b[0].value * b[1].d1 * b[2].d1};
        for (int q = 0; q < 10; ++q) s.w[q] += t[q];
        for (int c = 0; c < channels; ++c)
            for (int q = 0; q < 10; ++q) s.n[c][q] += control[a * size_t(channels) + size_t(c)] * t[q];
    }
    return s;
}

} // namespace test
} // namespace tsvdb
