// SPDX-License-Identifier: Apache-2.0
/// @file Materials.h
/// @brief Splitting a heterogeneous volume into materials, to fit each on its own.
///
/// A material interface is a step in the data, and a C2 cubic spline needs 1-voxel cells for
/// about three voxels either side of a step to stay within a tolerance of 1%; inside one
/// material the data of a heterogeneous object are usually smooth. So fitGrids can fit a
/// spline per material (FitOptions::materials), each with its material's voxels as its voxel
/// mask: the model holds a label per voxel (model::ActiveBlocks) and evaluates, at a point,
/// the part of the material of its nearest voxel. The materials are the connected regions of
/// voxels whose face neighbours differ by less than a jump in every channel of every grid.
#pragma once

#include <tsvdb/model/ActiveBlocks.h>

#include <openvdb/openvdb.h>

#include <cstdint>
#include <vector>

namespace tsvdb {
namespace fit {

struct MaterialOptions {
    /// Two face neighbours belong to different materials when a channel of a grid differs
    /// between them by at least this fraction of the grid's value range.
    double jump = 0.1;
    /// Connected regions of fewer voxels are no materials of their own: each joins the
    /// material it shares the most faces with (a speck, or a thin layer where a boundary is
    /// blurred, would cost more as a spline of its own than inside its neighbour).
    uint64_t minVoxels = 64;
    /// No split unless the regions of at least minVoxels hold this share of the voxels: where
    /// most voxels lie in small regions the data vary steeply everywhere (the ramp of a fog
    /// volume, an MRI's tissue boundaries), and there is no material to fit on its own.
    double minCoverage = 0.9;
    /// No split unless this share of the faces between regions lies between two regions of
    /// at least minVoxels: the interfaces between materials, which the split takes out of
    /// the fit. Where most such faces touch small regions, the steps are those of steep
    /// data (a fog volume's ramp, broken into specks), not of materials.
    double minInterfaceShare = 0.5;
    bool threaded = true;
};

/// What segmentMaterials found.
struct MaterialSplit {
    /// Per voxel of the topology its material, 1 ... count (inactive elsewhere, reading 0);
    /// null when the volume is not split (count < 2).
    model::LabelTree::Ptr labels;
    int count = 0;
    std::vector<uint64_t> voxels; ///< per material (index material - 1)
    size_t regions = 0;           ///< connected regions found
    size_t largeRegions = 0;      ///< of them, those of at least minVoxels voxels
    double coverage = 0.0;        ///< share of the voxels in those
    uint64_t regionFaces = 0;     ///< faces between voxels of two regions
    uint64_t interfaceFaces = 0;  ///< of them, those between two large regions
};

/// Split the active voxels of @a topology (the union of the grids' active voxels; tiles count
/// voxel by voxel) into materials, from the values of @a grids (float, double or vec3s, each
/// read at every voxel of the topology as the fit reads it: its value there, active or not)
/// scaled by @a ranges (one per grid, > 0: its value range). Materials are numbered in the
/// order of their first voxel in the topology's leaf order; there are at most
/// model::kMaxMaterials (beyond that, the smallest regions join their neighbours as small
/// ones do). Deterministic, for any thread count.
/// @throw ValueError for an unsupported grid type or a range that is not positive.
MaterialSplit segmentMaterials(const openvdb::GridCPtrVec& grids, const std::vector<double>& ranges,
                               const openvdb::MaskTree& topology, const MaterialOptions& options = MaterialOptions());

/// The voxels of material @a label (full blocks as active tiles, partial ones as leaves).
openvdb::MaskTree::Ptr materialMask(const model::LabelTree& labels, int label);

/// A grid of @a grid's type, name, class, transform and background, active exactly at the
/// active voxels of @a mask, holding @a grid's values there (a material's data to fit).
/// @throw ValueError for an unsupported grid type.
openvdb::GridBase::Ptr restrictToMask(const openvdb::GridBase& grid, const openvdb::MaskTree& mask);

} // namespace fit
} // namespace tsvdb
