// SPDX-License-Identifier: Apache-2.0
/// @file BezierField.h
/// @brief Bezier extraction of a T-spline attribute: per element, the tricubic Bernstein
/// coefficients of the numerator (one set per channel) and, where the basis does not sum to
/// one, of the denominator sum_a B_a (METHOD.md section 4).
///
/// Evaluation is a cell lookup in the octree, a scan of at most a few breakpoints, and a
/// separable contraction of 64 coefficients (de Casteljau-free Bernstein sums): no search over
/// anchors. Elements whose denominator is identically one (everywhere away from T-junction
/// neighbourhoods, since the boundary is clamped) store no denominator and skip the division.
#pragma once

#include <tsvdb/lattice/TLattice.h>

#include <cstdint>
#include <memory>
#include <vector>

namespace tsvdb {
namespace model {

using Vec3d = openvdb::math::Vec3d;

/// Maximum channels of one attribute (scalar or RGB/vector).
constexpr int kMaxChannels = 3;

/// Value and derivatives of all channels of an attribute at one point, in the coordinates
/// the evaluation was asked in (index or world). Hessian order: xx, yy, zz, xy, xz, yz.
struct EvalResult {
    double value[kMaxChannels] = {0, 0, 0};
    double grad[kMaxChannels][3] = {};
    double hess[kMaxChannels][6] = {};
};

class BezierField {
public:
    BezierField() = default;

    /// Extract from @a lattice (built) and control values laid out anchor-major
    /// (control[a * channels + c]).
    void build(std::shared_ptr<const lattice::TLattice> lattice, const double* control, int channels,
               bool threaded = true);

    int channels() const { return mChannels; }
    size_t elementCount() const { return mOffsets.empty() ? 0 : mOffsets.size() - 1; }
    bool isRational(size_t e) const
    {
        return mOffsets[e + 1] - mOffsets[e] == uint64_t(mChannels + 1) * 64;
    }
    /// Number of elements that carry a denominator.
    size_t rationalElementCount() const;
    /// Bytes held by the coefficients.
    size_t memoryBytes() const { return mCoeffs.size() * sizeof(double) + mOffsets.size() * 8; }

    /// Evaluate at index-space point @a p. @a order: 0 values, 1 + gradient, 2 + Hessian.
    /// @return false (and @a out untouched) when @a p lies outside the domain.
    bool eval(const Vec3d& p, int order, EvalResult& out) const;
    /// Value of the denominator (sum of the basis functions) at @a p; 0 outside the domain.
    double basisSum(const Vec3d& p) const;

private:
    std::shared_ptr<const lattice::TLattice> mLattice;
    int mChannels = 0;
    std::vector<uint64_t> mOffsets; ///< per element into mCoeffs, size elementCount()+1
    std::vector<double> mCoeffs;    ///< per element: channels x 64 [+ 64 denominator]
};

} // namespace model
} // namespace tsvdb
