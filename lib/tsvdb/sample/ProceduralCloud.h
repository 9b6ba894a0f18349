// SPDX-License-Identifier: Apache-2.0
/// @file ProceduralCloud.h
/// @brief A procedural cumulus-like cloud: a fog density with fBm detail down to the voxel scale
/// inside a lumpy envelope, empty (inactive) space around it. Benchmark data for compactness
/// where the detail, not a few sharp interfaces, is what costs bits.
#pragma once

#include <openvdb/openvdb.h>

#include <cstdint>

namespace tsvdb {
namespace sample {

struct ProceduralCloud {
    int size = 128;         ///< grid edge in voxels (index space [0, size)^3)
    double voxelSize = 1.0; ///< world units per voxel
    uint64_t seed = 1;

    /// FloatGrid "density" (fog volume, background 0), active where the density is non-zero.
    openvdb::FloatGrid::Ptr makeGrid() const;
    /// Density in [0, 1] at index-space point @a p.
    float density(const openvdb::Vec3d& p) const;
};

} // namespace sample
} // namespace tsvdb
