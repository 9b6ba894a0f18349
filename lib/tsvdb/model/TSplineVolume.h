// SPDX-License-Identifier: Apache-2.0
/// @file TSplineVolume.h
/// @brief A heterogeneous model: several named T-spline attributes over one domain, with the
/// index-to-world transform of the source grids and the active-block mask.
///
/// Each attribute is M(x) = sum_a p_a B_a(x) / sum_a B_a(x) (METHOD.md eq. 20); the division
/// is skipped on elements where the basis already sums to one. Outside the active blocks
/// (masked evaluation) or outside the domain an attribute equals its background value, with
/// zero derivatives.
///
/// A model of materials (ActiveBlocks::materialCount() > 0) holds, per attribute, one part
/// per material: a T-spline of its own lattice fitted on that material's voxels. At a point
/// the attribute is the part of the material labelled at its nearest voxel (as the voxel
/// mask is tested), so a material interface is a step between voxels, as in the source.
#pragma once

#include <tsvdb/model/ActiveBlocks.h>
#include <tsvdb/model/Attribute.h>

#include <openvdb/math/Mat4.h>
#include <openvdb/math/Transform.h>

#include <algorithm>
#include <string>
#include <utility>
#include <vector>

namespace tsvdb {
namespace model {

using Mat4d = openvdb::math::Mat4d;

class TSplineVolume {
public:
    /// A model over the lattice domain [origin, origin + rootSize * rootCounts] (index units).
    TSplineVolume(const lattice::Coord& origin, int32_t rootSize, const lattice::Coord& rootCounts);

    /// @name Domain and transform
    /// @{
    const lattice::Coord& origin() const { return mOrigin; }
    int32_t rootSize() const { return mRootSize; }
    const lattice::Coord& rootCounts() const { return mRootCounts; }
    lattice::IntBox domain() const { return {mOrigin, mOrigin + lattice::scaled(mRootCounts, mRootSize)}; }
    /// An empty lattice over this model's domain (to refine and give to an attribute).
    lattice::TLattice makeLattice() const { return lattice::TLattice(mOrigin, mRootSize, mRootCounts); }

    /// Index-to-world matrix in OpenVDB's convention (row vectors: world = index * M).
    /// @throw ValueError if it is not an invertible affine map.
    void setIndexToWorld(const Mat4d& m);
    const Mat4d& indexToWorld() const { return mIndexToWorld; }
    /// Copy the transform of an OpenVDB grid. @throw ValueError for a non-linear map.
    void setTransform(const openvdb::math::Transform& xform);
    /// The transform as an OpenVDB Transform (affine map, simplified where possible).
    openvdb::math::Transform::Ptr transform() const;
    Vec3d indexToWorld(const Vec3d& ijk) const { return mIndexToWorld.transform(ijk); }
    Vec3d worldToIndex(const Vec3d& xyz) const { return mWorldToIndex.transform(xyz); }
    /// @}

    /// @name Active-block mask (empty = the whole domain is active)
    /// @{
    ActiveBlocks& activeBlocks() { return mBlocks; }
    const ActiveBlocks& activeBlocks() const { return mBlocks; }
    /// Number of active voxels of the source data (for bits-per-active-voxel figures).
    uint64_t activeVoxelCount() const { return mActiveVoxels; }
    void setActiveVoxelCount(uint64_t n) { mActiveVoxels = n; }
    /// Whether index point @a p is inside the domain and an active block.
    bool isActiveAt(const Vec3d& p) const;
    /// @}

    /// @name Attributes
    /// @{
    /// Add an attribute; its lattice must span this model's domain. Returns its index.
    /// @throw ValueError on a domain mismatch or duplicate name, or for a model of materials.
    size_t addAttribute(Attribute attr);
    /// Add an attribute of a model of materials: @a parts holds material 1's part, then
    /// material 2's, ... (materialCount() of them, one name, type, background and precision).
    /// Without materials, one part (addAttribute). @throw ValueError as addAttribute, or on a
    /// part count or a part that does not match.
    size_t addAttribute(std::vector<Attribute> parts);
    size_t attributeCount() const { return mAttributes.size(); }
    /// Attribute @a i: its field, or with materials its first part (name, type, background and
    /// precision are those of every part; evaluate through the model, or part by part).
    const Attribute& attribute(size_t i) const { return mAttributes.at(i).front(); }
    Attribute& attribute(size_t i) { return mAttributes.at(i).front(); }
    /// Parts per attribute: materialCount(), or 1 without materials.
    size_t partCount() const { return size_t(std::max(1, mBlocks.materialCount())); }
    /// Part @a k (material k + 1) of attribute @a i; part 0 is attribute(i).
    const Attribute& part(size_t i, size_t k) const { return mAttributes.at(i).at(k); }
    Attribute& part(size_t i, size_t k) { return mAttributes.at(i).at(k); }
    /// The part of attribute @a i that holds its value at index point @a p (the material of
    /// the nearest voxel; part 0 where none is labelled, or without materials).
    const Attribute& partAt(size_t i, const Vec3d& p) const
    {
        const int l = mBlocks.labelAt(openvdb::Coord::round(p));
        return mAttributes[i][l > 0 ? size_t(l - 1) : 0];
    }
    /// The fit statistics of attribute @a i over all its parts (its own without materials):
    /// samples and control points summed, the largest max error, the mean errors weighted
    /// by the samples.
    FitStats fitStats(size_t i) const;
    /// @throw LookupError naming the attribute and the ones that exist.
    size_t attributeIndex(const std::string& name) const;
    /// -1 when absent.
    int64_t findAttribute(const std::string& name) const;
    /// @}

    /// @name Free-form metadata (e.g. the command line that made the model)
    /// @{
    std::vector<std::pair<std::string, std::string>>& metadata() { return mMeta; }
    const std::vector<std::pair<std::string, std::string>>& metadata() const { return mMeta; }
    void setMeta(const std::string& key, const std::string& value);
    /// Empty string when absent.
    std::string meta(const std::string& key) const;
    /// @}

    /// @name Evaluation
    /// @{
    /// Evaluate attribute @a attr at index point @a ijk. @a order: 0 value, 1 + gradient,
    /// 2 + Hessian (index-space derivatives). With @a masked, points outside the active blocks
    /// give the background. @return whether the point was inside the model.
    bool evalIndex(size_t attr, const Vec3d& ijk, int order, EvalResult& out, bool masked = true) const;
    /// Same at world point @a xyz; derivatives with respect to world coordinates.
    bool evalWorld(size_t attr, const Vec3d& xyz, int order, EvalResult& out, bool masked = true) const;
    /// evalIndex at @a n index points into @a out (prefetching, see BezierField::evalBatch).
    void evalIndexBatch(size_t attr, const Vec3d* ijk, size_t n, int order, EvalResult* out,
                        bool masked = true, bool threaded = true) const;
    /// evalWorld at @a n world points into @a out.
    void evalWorldBatch(size_t attr, const Vec3d* xyz, size_t n, int order, EvalResult* out,
                        bool masked = true, bool threaded = true) const;
    /// Values at @a n index points into @a values (n x channels).
    void valuesIndex(size_t attr, const Vec3d* ijk, size_t n, double* values, bool masked = true,
                     bool threaded = true) const;
    /// Values and index-space gradients at @a n index points: values (n x channels),
    /// gradients (n x channels x 3).
    void gradientsIndex(size_t attr, const Vec3d* ijk, size_t n, double* values, double* gradients,
                        bool masked = true, bool threaded = true) const;
    /// Turn the index-space derivatives (gradient for @a order >= 1, Hessian for 2) of the
    /// first @a channels channels of @a r into world-space ones (chain rule through the
    /// affine index-to-world map).
    void derivativesToWorld(int channels, int order, EvalResult& r) const { toWorld(channels, order, r); }
    /// @}

private:
    void fillBackground(const Attribute& a, EvalResult& out) const;
    /// Index-space derivatives in @a r -> world-space derivatives.
    void toWorld(int channels, int order, EvalResult& r) const;

    lattice::Coord mOrigin;
    int32_t mRootSize;
    lattice::Coord mRootCounts;
    Mat4d mIndexToWorld, mWorldToIndex;
    openvdb::math::Mat3d mJacobian; ///< d(index)/d(world), for derivative chain rules
    ActiveBlocks mBlocks;
    uint64_t mActiveVoxels = 0;
    std::vector<std::vector<Attribute>> mAttributes; ///< per attribute its parts (one without materials)
    std::vector<std::pair<std::string, std::string>> mMeta;
};

/// Domain covering the voxel box @a voxels (inclusive) with root cells of @a rootSize: origin
/// aligned down to a multiple of 8 (VDB leaf nodes), root counts rounded up.
void domainFor(const openvdb::CoordBBox& voxels, int32_t rootSize, lattice::Coord& origin,
               lattice::Coord& rootCounts);

} // namespace model
} // namespace tsvdb
