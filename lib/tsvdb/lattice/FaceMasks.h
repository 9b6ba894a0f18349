// SPDX-License-Identifier: Apache-2.0
/// @file FaceMasks.h
/// @brief The knot vectors of every anchor of an octree T-lattice from per-line bit masks of
/// its leaves' faces: a few word operations per anchor instead of a walk through the leaves.
///
/// Along axis A, an anchor's knots are its position and the two nearest faces on each side
/// (perpendicular to A) of the leaves around the line through it along A, the domain's faces
/// repeated where fewer remain (TLattice::inferKnots, LeafLocator::vertexKnots). Those leaves
/// are the ones holding the (up to) four voxel columns along A that touch the line. Per voxel
/// column, one bit per integer position 0 .. n along A (relative to the domain origin) marks
/// where a leaf of the column starts, and n; a line's mask is the OR of its columns' masks,
/// and an anchor's knots are the nearest set bits on each side of it in its line's mask (a
/// bit scan in a word or two: knot steps are leaf edges, at most the root size).
///
/// The column masks come from the leaf-size maps of a LeafLocator (a root of one leaf size
/// sets a fixed pattern; a refined root one bit per voxel that starts its leaf), are ORed
/// into the line masks and freed. Memory: per axis, (n + 1) bits per lattice line along it,
/// about 3 / 8 byte per voxel of the domain whatever the refinement; bytesFor() says how much
/// before a caller builds them (the brick build walks the leaves instead, LeafLocator::knots,
/// where the masks would outweigh the model).
#pragma once

#include <tsvdb/lattice/TLattice.h>

#include <array>
#include <cstdint>
#include <vector>

namespace tsvdb {
namespace lattice {

class FaceMasks {
public:
    /// Bytes the masks of a lattice with domain @a domain hold (the column masks the build
    /// holds on top for a while are about as large).
    static size_t bytesFor(const IntBox& domain);
    /// The masks of the lattice @a locator was built from (a locator with the maps:
    /// !needsLattice()). The result does not depend on @a threaded.
    /// @throw ValueError for a locator without the maps.
    explicit FaceMasks(const LeafLocator& locator, bool threaded = true);

    /// The knot vectors along every axis of the anchor at lattice vertex @a rel with phantom
    /// @a phantom (its position and knots relative to the domain origin): what
    /// LeafLocator::knots gives there, less the origin.
    void knots(const int32_t rel[3], const std::array<int8_t, 3>& phantom, std::array<IntKnots, 3>& out) const
    {
        axisKnots<0>(rel, phantom[0], out[0]);
        axisKnots<1>(rel, phantom[1], out[1]);
        axisKnots<2>(rel, phantom[2], out[2]);
    }

private:
    /// The other two axes of axis @a a, ascending: the coordinates of its lines.
    static constexpr int lowOther(int a) { return a == 0 ? 1 : 0; }
    static constexpr int highOther(int a) { return a == 2 ? 1 : 2; }
    /// Knots along axis A of the vertex @a rel (relative), with phantom component @a ph.
    template <int A> void axisKnots(const int32_t rel[3], int8_t ph, IntKnots& out) const
    {
        constexpr int P = lowOther(A), Q = highOther(A);
        const int32_t n = mSize[A], x = rel[A];
        const uint64_t* m = mLines[A].data() + (size_t(rel[P]) * (size_t(mSize[Q]) + 1) + size_t(rel[Q])) * mWords[A];
        // The nearest face above y (y < n: bit n is set) and below y (y > 0: bit 0 is set).
        auto above = [m](int32_t y) {
            const int32_t i = y + 1;
            size_t w = size_t(i) >> 6;
            uint64_t b = m[w] & (~uint64_t(0) << (i & 63));
            while (!b) b = m[++w];
            return int32_t(w * 64) + __builtin_ctzll(b);
        };
        auto below = [m](int32_t y) {
            const int32_t i = y - 1;
            size_t w = size_t(i) >> 6;
            const int r = i & 63;
            uint64_t b = m[w] & (r == 63 ? ~uint64_t(0) : (uint64_t(2) << r) - 1);
            while (!b) b = m[--w];
            return int32_t(w * 64) + 63 - __builtin_clzll(b);
        };
        const int32_t k3 = x == n ? n : above(x), k1 = x == 0 ? 0 : below(x);
        if (ph < 0) { // a phantom copy at the lower face (LeafLocator::knots)
            out = {{0, 0, 0, 0, k3}};
        } else if (ph > 0) {
            out = {{k1, n, n, n, n}};
        } else {
            out = {{k1 == 0 ? 0 : below(k1), k1, x, k3, k3 == n ? n : above(k3)}};
        }
    }
    std::array<int32_t, 3> mSize{{0, 0, 0}}; ///< domain extent
    /// Per axis a: the masks of its lattice lines, (i, j) = the other two coordinates in
    /// ascending axis order, j fastest (as anchor keys: consecutive anchors read nearby
    /// masks), mWords[a] words each.
    std::array<std::vector<uint64_t>, 3> mLines;
    std::array<size_t, 3> mWords{{0, 0, 0}};
};

} // namespace lattice
} // namespace tsvdb
