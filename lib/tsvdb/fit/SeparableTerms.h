// SPDX-License-Identifier: Apache-2.0
/// @file SeparableTerms.h
/// @brief Internal to lib/tsvdb/fit (not installed): the normal matrix entry by entry, from
/// 1-D integrals of the lattice's axis functions.
///
/// Every blending function is a product of three 1-D cubic B-splines, so two of them, a and
/// b, give matrix entries that factor into 1-D quantities of their axis functions:
/// - the thin-plate term integrates products of derivatives of the numerators B_a B_b over the
///   domain: sum over the six derivative pairs of products of the 1-D moments
///   m_d(f, g) = integral of f^(d) g^(d) over the domain (d = 0, 1, 2);
/// - the data term sum_k phi_a(x_k) phi_b(x_k), where every sample position of the domain's
///   integer grid is a sample and the basis is a partition of unity (phi = B), is the product
///   of the 1-D sums s(f, g) = sum over integer positions x of f(x) g(x).
/// Elements where that does not hold (a position without a sample, or a normalised basis)
/// add their exact data Gram minus this separable one (NormalEquations.cc). The entries thus
/// cost a few table look-ups each, and no element matrix is formed where the lattice is
/// regular and the volume dense: the assembly's cost follows the matrix, not the elements'
/// 64 x 64 blocks.
///
/// The 1-D quantities are computed once per pair of distinct axis functions whose supports
/// overlap inside the domain (an octree lattice has few distinct knot vectors per axis).
/// They are exact: Gauss-Legendre with 4 points per piece of the pair's merged knots, and the
/// sample positions as the elements take them (lo..hi-1 of each element, plus the domain's
/// upper face).
#pragma once

#include <tsvdb/lattice/TLattice.h>

#include <array>
#include <cstdint>
#include <vector>

namespace tsvdb {
namespace fit {
namespace detail {

class SeparableTerms {
public:
    /// 1-D quantities of a pair of axis functions f, g.
    struct Moments {
        double s = 0.0;  ///< sum of f g over the integer sample positions
        double m0 = 0.0; ///< integral of f g
        double m1 = 0.0; ///< integral of f' g'
        double m2 = 0.0; ///< integral of f'' g''
    };

    /// The tables for the anchors of @a lat, or (@a anchors non-null) for those listed only:
    /// Row::set and Row::entry then take listed anchors only.
    SeparableTerms(const lattice::TLattice& lat, bool threaded, const std::vector<uint32_t>* anchors = nullptr);

    /// The 1-D quantities of two knot vectors over the domain [lo, hi] of one axis (an
    /// independent computation, used by the tables and by tests).
    static Moments moments(const lattice::IntKnots& f, const lattice::IntKnots& g, int32_t lo, int32_t hi);

    size_t functionCount(int axis) const { return mAxis[axis].functions.size(); }
    size_t pairCount(int axis) const { return mAxis[axis].partner.size(); }

    /// The entries of one row at a time (one per thread: it holds a slot array per axis).
    class Row {
    public:
        explicit Row(const SeparableTerms& terms);
        /// Make @a a the row's anchor.
        void set(uint32_t a);
        /// Separable data term + sigma * thin-plate term of the row's anchor and anchor @a b,
        /// which must be coupled with it (open supports overlapping inside the domain).
        double entry(uint32_t b, double sigma) const
        {
            const std::array<uint32_t, 3>& fb = mTerms->mFunctionOf[b];
            const Moments& x = mTerms->mAxis[0].value[mSlot[0][fb[0]]];
            const Moments& y = mTerms->mAxis[1].value[mSlot[1][fb[1]]];
            const Moments& z = mTerms->mAxis[2].value[mSlot[2][fb[2]]];
            return x.s * y.s * z.s + sigma * (x.m2 * y.m0 * z.m0 + x.m0 * y.m2 * z.m0 + x.m0 * y.m0 * z.m2 +
                                              2.0 * (x.m1 * y.m1 * z.m0 + x.m1 * y.m0 * z.m1 + x.m0 * y.m1 * z.m1));
        }

    private:
        const SeparableTerms* mTerms;
        std::vector<uint32_t> mSlot[3]; ///< partner function -> pair index, for the row's functions
    };

private:
    struct Axis {
        std::vector<lattice::IntKnots> functions; ///< distinct knot vectors, ascending
        std::vector<uint32_t> start;              ///< per function: its pairs' range (CSR)
        std::vector<uint32_t> partner;            ///< the other function of each pair
        std::vector<Moments> value;
    };
    Axis mAxis[3];
    std::vector<std::array<uint32_t, 3>> mFunctionOf; ///< per anchor: its function on each axis
};

} // namespace detail
} // namespace fit
} // namespace tsvdb
