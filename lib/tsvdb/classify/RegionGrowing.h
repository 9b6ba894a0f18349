// SPDX-License-Identifier: Apache-2.0
/// @file RegionGrowing.h
/// @brief Volume classification (METHOD.md 7): seeded region growing by thresholding, several
/// seeds per feature, overlaps between features resolved by erosion, into a label grid.
///
/// Each feature grows from its seeds through 6-connected voxels whose value lies in
/// [lo, hi]. A voxel claimed by several features is resolved in two ways:
/// - nested features (at least 95% of one region lies inside another, larger one, e.g. a
///   core inside the organ around it): the nested, smaller feature keeps its voxels;
/// - neighbours whose threshold intervals overlap (a band between two materials claimed by
///   both): the voxel goes to the feature in which it lies deepest, i.e. which survives the
///   most 6-neighbourhood erosions of that feature's region, so the band is split along its
///   middle; ties go to the feature whose interval centre is nearer the voxel's value, then
///   to the earlier feature.
#pragma once

#include <openvdb/openvdb.h>

#include <string>
#include <vector>

namespace tsvdb {
namespace classify {

struct Feature {
    std::string name;
    double lo = 0.0, hi = 0.0;
    std::vector<openvdb::Coord> seeds; ///< voxel index coordinates
};

/// Parse "NAME:LO:HI:I,J,K[;I,J,K...]". @throw ValueError naming the problem.
Feature parseFeature(const std::string& spec);

struct FeatureResult {
    uint64_t grown = 0;       ///< voxels reached by region growing
    uint64_t labelled = 0;    ///< voxels that kept this label after resolving overlaps
    std::vector<openvdb::Coord> rejectedSeeds; ///< seeds outside [lo, hi] or outside the grid
};

struct Classification {
    openvdb::Int32Grid::Ptr labels; ///< 0 = none, feature k -> k + 1; the input's transform
    std::vector<FeatureResult> features;
    uint64_t overlapVoxels = 0; ///< voxels claimed by more than one feature
};

/// Classify @a grid. Growth is confined to the bounding box of its active voxels (inactive
/// voxels there count with their stored value, usually the background).
/// @throw ValueError for an empty feature list or an empty grid.
Classification classify(const openvdb::FloatGrid& grid, const std::vector<Feature>& features,
                        bool threaded = true);

} // namespace classify
} // namespace tsvdb
