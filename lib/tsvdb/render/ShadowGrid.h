// SPDX-License-Identifier: Apache-2.0
/// @file ShadowGrid.h
/// @brief Shadow transmittance precomputed once per directional light (METHOD.md 9), instead
/// of a shadow ray marched from every primary sample as vdb_render does.
///
/// What is stored is the weighted optical depth toward the light,
///   tau(x) = integral_{s0}^{inf} d(x + s L) w(s) ds,   w(s) = 1 / (1 + gain s),
/// with d the density (values below the cutoff count as empty) and s in voxels: vdb_render's
/// shadow model, whose march scales each step by 1 / (1 + gain s). Its first shadow sample
/// sits one shadow step out and the shadow density falls off along the ray near a surface,
/// so its sum is closest to the integral from s0 = shadowstep (s0 = shadowstep / 2 gives an
/// image much further from vdb_render's).
/// The transmittance of channel c is then exp(-sigma_c tau(x)).
///
/// How: w is approximated by a sum of K exponentials a_j exp(-lambda_j s) (least squares,
/// max error below 0.3%), and each exponential moment J_j(x) = integral d(x + s L)
/// exp(-lambda_j s) ds obeys a one-step recursion along L. The grid (spacing h voxels) is
/// aligned with the light, so each grid column is one shadow ray: the recursion runs down
/// the column exactly (no interpolation between columns, hence no numerical diffusion of the
/// shadow), at one density evaluation per grid point: O(N^3), not O(N^4) for a march per
/// point. Shading reads tau trilinearly in light space.
///
/// Lazy mode (ShadowSettings::lazy, what the renderer uses): a column is computed from the
/// light down to the deepest point looked up in it, on the first lookup that needs it. Only
/// the part of the volume between the light and the visible samples is evaluated (a small
/// share of the grid behind an opaque surface). The recursion is the same, so
/// the values are bit-identical to the eager grid's, in any lookup order and thread count.
#pragma once

#include <tsvdb/render/BlockScene.h>

#include <functional>
#include <memory>
#include <vector>

namespace tsvdb {
namespace render {

struct ShadowSettings {
    Vec3d lightDir{0.3, 0.3, 0.0}; ///< toward the light, index space (normalised here)
    double gain = 0.2;              ///< vdb_render's -gain
    double offset = 3.0;            ///< s0, voxels (vdb_render look: shadowstep)
    double spacing = 2.0;           ///< grid spacing h, voxels
    double cutoff = 0.005;          ///< densities below this are empty
    int terms = 8;                  ///< K exponentials
    bool lazy = false;              ///< compute columns on demand (see the file comment)
};

class ShadowGrid {
public:
    /// Densities at n index points: density(points, n, out). Called from several threads at
    /// once when @a threaded.
    using DensityFn = std::function<void(const Vec3d*, size_t, double*)>;

    /// Precompute over @a bounds (index space; outside it the density is taken as zero), or
    /// with s.lazy prepare to compute on demand (@a density is then kept and called from the
    /// threads that look up tau).
    ShadowGrid(const Box& bounds, const ShadowSettings& s, const DensityFn& density,
               bool threaded = true);
    ~ShadowGrid();
    ShadowGrid(const ShadowGrid&) = delete;
    ShadowGrid& operator=(const ShadowGrid&) = delete;

    /// Weighted optical depth tau at index point @a p (trilinear; 0 outside the grid).
    /// Thread-safe, also in lazy mode.
    double opticalDepth(const Vec3d& p) const;
    /// Grid points whose density has been evaluated (pointCount() unless lazy).
    size_t evaluatedPointCount() const;

    /// The exponential sum approximating w: w(s) ~ sum_j a[j] exp(-lambda[j] s).
    const std::vector<double>& weights() const { return mA; }
    const std::vector<double>& rates() const { return mLambda; }
    /// Max |sum - w| on the fitted range (for -v and the tests).
    double kernelError() const { return mKernelError; }
    size_t pointCount() const { return mPoints; }
    size_t memoryBytes() const { return mPoints * sizeof(float); }

private:
    /// tau is stored column by column (a column's levels contiguous) and not zero-filled: a
    /// lazy grid's pages are touched, and take memory, only where columns are computed.
    size_t index(size_t col, int k) const { return col * size_t(mDim[2]) + size_t(k); }
    float at(int i, int j, int k) const { return mTau[index(size_t(j) * size_t(mDim[0]) + size_t(i), k)]; }
    /// Compute column @a col (i + dim0 * j) down to level @a k (levels count up toward the
    /// light), continuing from where it stopped; callers hold the column's lock in lazy mode.
    void extendColumn(size_t col, int k) const;
    /// Lazy mode: make sure column @a col is computed down to level @a k.
    void ensureColumn(size_t col, int k) const;

    Vec3d mAxis[3]; ///< light space: U, V across the light, W toward it
    double mLo[3];  ///< grid origin in light-space coordinates
    double mH;
    int mDim[3];
    size_t mPoints = 0;
    std::unique_ptr<float[]> mTau; ///< written by the (const) lazy lookups, each level once
    std::vector<double> mA, mLambda;
    double mKernelError = 0.0;
    struct Columns; ///< recursion state per column (its lowest level, J and d there), locks
    std::unique_ptr<Columns> mCols;
};

/// Fit w(s) = 1 / (1 + gain s) on [0, smax] by K exponentials (exposed for tests).
void fitShadowKernel(double gain, double smax, int terms, std::vector<double>& a,
                     std::vector<double>& lambda, double* maxError = nullptr);

} // namespace render
} // namespace tsvdb
