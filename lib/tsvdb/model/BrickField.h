// SPDX-License-Identifier: Apache-2.0
/// @file BrickField.h
/// @brief A T-spline attribute rewritten as one uniform cubic B-spline per 8^3-voxel block
/// (exactly, but for 16-bit coefficients within a reported bound): the renderer's evaluation form.
///
/// Every blending function of an octree T-lattice is a product of three univariate cubic
/// B-splines with integer knots. If the knots of every anchor whose support meets a block are
/// multiples of a power of two s (relative to the domain origin), each of those functions lies
/// in the space of cubic B-splines with knots every s voxels (open, clamped at the domain
/// faces like the lattice), and knot insertion gives its coefficients there: one per axis for
/// an anchor of uniform spacing s, a few across a 2:1 grading step. On the block, then,
///   M(x) = N(x) / D(x),  N = sum_a p_a B_a,  D = sum_a B_a
/// with N and D uniform B-splines of spacing s, stored as a brick of (8 / s + 3)^3
/// coefficients each: the functions non-zero on the block. Evaluation is a 4 x 4 x 4 read from
/// the brick and the separable contraction of a Bezier element; nothing is extracted or
/// searched at render time, and memory follows the blocks, not the Bezier expansion of the
/// cells (64 coefficients per element and channel).
///
/// A block whose denominator coefficients are all one (the basis sums to one there, as
/// everywhere away from T-junctions) stores no denominator and skips the division; in a
/// block that stores one, so does a cell whose 64 denominator coefficients are all one (a
/// bit per cell after the coefficients). A block whose values are constant stores no brick.
/// Bounds over a box follow from the convex-hull property: M is a convex combination of the
/// coefficient ratios N_g / D_g of the functions non-zero in the box (all D_g >= 0), which
/// are tighter than the control values around it.
///
/// After its coefficients a brick keeps, per cell of its spacing and channel, a byte: an upper
/// bound of the value over the cell (the largest ratio N_g / D_g of the cell's 4 x 4 x 4
/// functions as stored, plus a margin for the float rounding of evaluation, rounded up to
/// 1/255 of the brick's range of those bounds). A renderer asks for it before evaluating
/// (evalBelow()): a sample that cannot reach its threshold (in front of a fog volume's edge)
/// costs a byte instead of a contraction. It costs about a fifth of a 16-bit brick's bytes.
///
/// A lazy field (buildLazy(), what an evaluation-only read makes) sums a block's brick on
/// its first evaluation: a render sums only the blocks its rays and shadows reach.
/// The build finds each block's anchors, stores the list of those of a block that is not
/// constant (delta-coded), and keeps what summing needs (anchor keys, control values, knot
/// spacings and irregular knots). A brick is the same bits whichever thread sums it, and
/// when; evaluations are thread-safe (a brick is summed once, under a lock of its block).
///
/// Coefficients are stored in 16 bits. Per brick and coefficient set (each channel's N, and D),
/// c = lo + scale (q + 32767), with q a signed 16-bit integer, lo the set's least coefficient
/// and scale its range / 65534. Each coefficient moves by about half a step at most (1/131068
/// of its set's range), and the least one (the background beside a fog volume's edge, say)
/// not at all when it is a float. The weights are a partition of unity, so a value moves by
/// no more than its coefficients do: e_N, or (e_N + max |N_g / D_g| e_D) / min D_g for N / D.
/// quantisationError() reports that bound per channel. A brick whose denominator coefficients
/// come near zero (min D_g < 1/16) stays in float. The contraction runs on the integers in
/// float (signed, to halve its rounding) and applies lo and scale once, so evaluation costs
/// what float bricks cost and reads half the bytes.
#pragma once

#include <tsvdb/lattice/TLattice.h>
#include <tsvdb/model/BezierField.h>

#include <array>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

namespace tsvdb {
namespace model {

class BrickField {
public:
    BrickField();
    ~BrickField();
    /// Blocks point into their bricks: movable, not copyable (share it through a pointer).
    BrickField(const BrickField&) = delete;
    BrickField& operator=(const BrickField&) = delete;
    BrickField(BrickField&&) noexcept;
    BrickField& operator=(BrickField&&) noexcept;

    /// Rewrite the attribute with @a lattice (built, with or without element anchors) and
    /// control values laid out anchor-major (control[a * channels + c]). The result does not
    /// depend on the thread count.
    /// @throw ValueError if an anchor's blending function is not in its block's space (it
    /// always is for a valid octree T-lattice).
    /// Needs only the lattice's octree and anchor keys (TLattice::buildKeys() suffices).
    void build(const lattice::TLattice& lattice, const double* control, int channels, bool threaded = true);
    /// The same from a lattice's leaf locator, anchor keys, domain and root size: the lattice
    /// itself may be gone when the locator does not need it (LeafLocator::needsLattice()).
    void build(const lattice::LeafLocator& locator, const std::vector<uint64_t>& keys, const lattice::IntBox& domain,
               int32_t rootSize, const double* control, int channels, bool threaded = true);
    /// The same as a lazy field (see the file comment), which sums each brick on its first
    /// use and keeps the keys and control values for that (in float when they all are).
    void buildLazy(const lattice::LeafLocator& locator, std::vector<uint64_t> keys, const lattice::IntBox& domain,
                   int32_t rootSize, std::vector<double> control, int channels, bool threaded = true);
    /// Sum every brick a lazy field has not summed yet (nothing for an eager one), after which
    /// the counts below are those of the eager build.
    void buildAllBricks(bool threaded = true) const;

    int channels() const { return mChannels; }
    size_t blockCount() const { return mBlocks.size(); }
    /// Blocks with a brick (not constant); a lazy field counts the blocks it has not summed
    /// yet (a few may turn out constant when summed).
    size_t brickCount() const;
    /// Bricks summed so far (brickCount() for an eager field).
    size_t builtBrickCount() const;
    /// Of the bricks summed, those with a denominator.
    size_t rationalBrickCount() const;
    /// Coefficients stored in the bricks summed.
    size_t coefficientCount() const;
    /// Bricks summed and stored in 16 bits (the others in float).
    size_t quantisedBrickCount() const;
    /// A bound of the error the 16-bit storage adds to channel @a c's values, in its units
    /// (0 when no brick summed is quantised); evaluation's float rounding comes on top, as
    /// for float.
    double quantisationError(int c) const;
    /// Bytes held (block records, bricks, and a lazy field's anchor lists and sources).
    size_t memoryBytes() const;

    /// Evaluate at index point @a p (value for @a order 0, + gradient for 1, + Hessian for 2;
    /// index-space derivatives, Hessian order xx, yy, zz, xy, xz, yz).
    /// @return false (and @a out untouched) outside the domain (a closed box).
    bool eval(const Vec3d& p, int order, EvalResult& out) const;
    /// An upper bound @a ub of channel @a c's value over the cell of the block's spacing that
    /// holds index point @a p (within 1/255 of the range of its brick's bounds above the
    /// largest coefficient ratio of its functions, and above anything eval() returns there):
    /// a byte per cell and channel, stored after the brick. Sums a lazy block's brick.
    /// @return false (@a ub untouched) outside the domain, or where the brick keeps no bounds
    /// (a float brick with a denominator).
    bool upperBound(const Vec3d& p, int c, double& ub) const;
    /// eval() of the value (order 0), unless the cell's upper bound of channel 0 is below
    /// @a below: then @a bounded is set and out.value[0] is that bound (a sample that cannot
    /// reach a threshold costs a byte read instead of an evaluation).
    /// @return false (@a out untouched) outside the domain.
    bool evalBelow(const Vec3d& p, double below, EvalResult& out, bool& bounded) const;
    /// How valueBounds treats a block of a lazy field whose brick is not summed.
    enum class Bounds {
        Coefficients, ///< sum the brick and bound by its coefficients (tightest)
        /// the range of the control values of the block's anchors, summed or not (the
        /// coefficient ratios are convex combinations of them): looser, sums nothing, and the
        /// same whatever has been summed
        Cheap
    };
    /// Bounds per channel over the index box [lo, hi] clipped to the domain (see the file
    /// comment). @return false (outputs untouched) when the box misses the domain.
    bool valueBounds(const Vec3d& lo, const Vec3d& hi, double* vmin, double* vmax,
                     Bounds mode = Bounds::Coefficients) const;

private:
    struct Block {
        /// The brick (N per channel, then D if rational) in mStore: int16 when kQuantised,
        /// else float; read through memcpy.
        const uint8_t* coeffs = nullptr;
        uint8_t shift = 0;    ///< knot spacing 1 << shift
        uint8_t flags = 0;    ///< kConstant, kRational, kQuantised
        uint8_t dims[3] = {0, 0, 0}; ///< brick extent per axis: block voxels / spacing + 3
        /// Offset of the brick's per-cell upper bounds from coeffs (0: it has none).
        uint32_t boundsAt = 0;
        float value[kMaxChannels] = {0, 0, 0}; ///< the value of a constant block
        /// Per coefficient set (channels, then D) of a quantised brick: coefficient =
        /// lo + scale * (stored value + 32767).
        float lo[kMaxChannels + 1] = {0, 0, 0, 0}, scale[kMaxChannels + 1] = {0, 0, 0, 0};
    };
    /// kLazy: a brick not summed at build (a lazy field's, see lazyBlock()).
    static constexpr uint8_t kConstant = 1, kRational = 2, kQuantised = 4, kLazy = 8;
    /// Coefficient i of set k of block @a b (its brick at @a data, @a vol per set), as the
    /// evaluation sees it.
    static double coefficient(const Block& b, const uint8_t* data, size_t vol, int k, size_t i)
    {
        const size_t j = size_t(k) * vol + i;
        if (b.flags & kQuantised) {
            int16_t q;
            std::memcpy(&q, data + j * sizeof(int16_t), sizeof(q));
            return double(b.lo[k]) + double(b.scale[k]) * (double(q) + 32767.0);
        }
        float f;
        std::memcpy(&f, data + j * sizeof(float), sizeof(f));
        return f;
    }
    size_t blockAt(const int32_t vox[3]) const
    {
        return (size_t(vox[2] >> 3) * size_t(mBlockCounts[1]) + size_t(vox[1] >> 3)) * size_t(mBlockCounts[0]) +
               size_t(vox[0] >> 3);
    }
    template <int Order> void evalT(const double x[3], const Block& b, const int32_t vox[3], EvalResult& out) const;
    /// Channel @a c's upper bound over the cell of brick @a b (with bounds) holding x.
    double cellBound(const Block& b, const double x[3], const int32_t vox[3], int c) const;
    /// The block holding index point @a p, with @a x (p relative to the origin) and @a vox
    /// (its voxel); a lazy block's brick summed. Null outside the domain (a closed box).
    const Block* blockOf(const Vec3d& p, double x[3], int32_t vox[3]) const;
    /// The index box of block @a bi.
    lattice::IntBox blockBox(size_t bi) const;
    /// Block @a bi of a lazy field with its brick summed (on the first call).
    const Block& lazyBlock(size_t bi) const;
    /// The sums of one block (defined in BrickField.cc): per anchor data and the summation.
    struct Sources;
    /// A lazy field's anchor lists, sources and summed bricks.
    struct Lazy;
    void buildFrom(const lattice::LeafLocator& locator, const std::vector<uint64_t>& keys, const lattice::IntBox& domain,
                   int32_t rootSize, Sources& src, std::unique_ptr<Lazy> lazy, bool threaded);

    int mChannels = 0;
    lattice::Coord mOrigin;
    std::array<int32_t, 3> mSize{{0, 0, 0}};        ///< domain extent (voxels)
    std::array<int32_t, 3> mBlockCounts{{0, 0, 0}}; ///< blocks per axis (the last may be partial)
    std::vector<Block> mBlocks;                     ///< x fastest
    std::vector<std::vector<uint8_t>> mStore;       ///< the bricks of each slab of blocks along x
    size_t mCoefficients = 0, mBrickCount = 0, mRationalCount = 0, mQuantisedCount = 0;
    std::array<double, kMaxChannels> mQuantError{{0, 0, 0}};
    std::unique_ptr<Lazy> mLazy;
};

} // namespace model
} // namespace tsvdb
