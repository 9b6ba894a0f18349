// SPDX-License-Identifier: Apache-2.0
/// @file ProceduralVolume.h
/// @brief A procedural heterogeneous object (colour + opacity) for demos, tests and
/// benchmarks, in the spirit of the thesis's Cube and Particle models: a block of material
/// with a smoothly varying colour, holding a sphere and a slab of other materials with sharp
/// interfaces; empty (inactive) space around the block.
#pragma once

#include <openvdb/openvdb.h>

namespace tsvdb {
namespace sample {

struct ProceduralVolume {
    int size = 64;           ///< grid edge in voxels (index space [0, size)^3)
    double voxelSize = 1.0;  ///< world units per voxel

    /// Opacity (FloatGrid "opacity") and colour (Vec3SGrid "Cd"), same transform; voxels
    /// are active where the opacity is non-zero.
    openvdb::GridPtrVec makeGrids() const;

    /// Field values at index-space point @a p.
    float opacity(const openvdb::Vec3d& p) const;
    openvdb::Vec3s colour(const openvdb::Vec3d& p) const;
    /// Distance (voxels) from @a p to the nearest material interface (block faces, sphere,
    /// slab faces), where the fields jump.
    double interfaceDistance(const openvdb::Vec3d& p) const;
};

} // namespace sample
} // namespace tsvdb
