// SPDX-License-Identifier: Apache-2.0
/// @file VdbBake.h
/// @brief Baking model attributes back into OpenVDB grids, at the source resolution, at any
/// other resolution (the model is continuous), or at the active voxels of a reference grid.
#pragma once

#include <tsvdb/model/TSplineVolume.h>

#include <openvdb/openvdb.h>

#include <functional>
#include <vector>

namespace tsvdb {
namespace io {

struct BakeOptions {
    /// Output voxels per model voxel along each axis (2: twice the resolution per axis).
    double scale = 1.0;
    /// When set, sample exactly at this grid's active voxels (and use its transform).
    openvdb::GridBase::ConstPtr like;
    /// Without @c like: voxels of the active blocks whose value is within this fraction of
    /// the attribute's value range of the background stay inactive (0 keeps every voxel).
    double backgroundTolerance = 1e-3;
    /// Also bake the world-space gradient (scalar attributes) as a Vec3SGrid NAME_gradient.
    bool gradient = false;
    bool threaded = true;
};

/// Bake attribute @a attr of @a m. The value grid is a FloatGrid (DoubleGrid when the model's
/// metadata says the source grid was double) or a Vec3SGrid, named after the attribute, with
/// its background and, from the metadata, the source grid class. Only voxels inside the
/// model's active blocks are filled (the output is sparse like the source).
/// @return the value grid, then the gradient grid when asked.
/// @throw ValueError for a bad scale or a non-uniform voxel size with a scale.
openvdb::GridPtrVec bakeAttribute(const model::TSplineVolume& m, size_t attr, const BakeOptions& opts);

/// Where a bake samples: output voxels and the model index points they sit at.
struct BakeTargets {
    std::vector<openvdb::Coord> voxels;
    std::vector<openvdb::Vec3d> modelIndex;
};
/// The active voxels and tiles (voxel by voxel) of @a like, through its transform.
/// @throw ValueError for a grid type other than float, double, vec3s, bool or mask.
BakeTargets likeTargets(const model::TSplineVolume& m, const openvdb::GridBase& like);
/// The voxels of index box @a bbox (inclusive) of @a xform whose model index point p is active
/// (TSplineVolume::isActiveAt(p): in the domain and rounding into an active block, and into
/// an active voxel of it where the model has a voxel mask), in block order.
/// @throw ValueError for a non-linear transform.
BakeTargets transformTargets(const model::TSplineVolume& m, const openvdb::math::Transform& xform,
                             const openvdb::CoordBBox& bbox, bool threaded = true);

/// The output transform for @a scale: the model's index-to-world map with index units
/// divided by @a scale.
openvdb::math::Transform::Ptr scaledTransform(const model::TSplineVolume& m, double scale);

} // namespace io
} // namespace tsvdb
