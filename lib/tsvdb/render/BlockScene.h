// SPDX-License-Identifier: Apache-2.0
/// @file BlockScene.h
/// @brief Empty-space skipping (METHOD.md 8.1): the boxes of the blocks that can hold visible
/// material, in an Embree BVH, answering "which parameter intervals of this ray lie in a box".
///
/// Boxes are Embree user geometry (RTC_GEOMETRY_TYPE_USER). The intersect callback records the
/// slab interval of every box the ray meets and leaves tfar alone, so traversal visits all of
/// them; the intervals are then sorted and touching ones merged. RTC_SCENE_FLAG_ROBUST keeps
/// rays along shared box edges from slipping between boxes.
#pragma once

#include <openvdb/math/Vec3.h>

#include <memory>
#include <vector>

namespace tsvdb {
namespace render {

using Vec3d = openvdb::math::Vec3d;

/// An axis-aligned box in index space.
struct Box {
    Vec3d lo, hi;
};

/// A parameter interval [t0, t1] along a ray.
struct Interval {
    double t0, t1;
};

class BlockScene {
public:
    /// Build the BVH over @a boxes. @throw Exception if Embree fails.
    explicit BlockScene(std::vector<Box> boxes);
    ~BlockScene();
    BlockScene(const BlockScene&) = delete;
    BlockScene& operator=(const BlockScene&) = delete;

    size_t boxCount() const { return mBoxes.size(); }
    const std::vector<Box>& boxes() const { return mBoxes; }

    /// The intervals of the ray org + t dir, t in [tnear, tfar], inside the boxes: sorted,
    /// disjoint, merged where they touch (gaps below @a mergeGap are closed). Thread-safe.
    void intervals(const Vec3d& org, const Vec3d& dir, double tnear, double tfar,
                   std::vector<Interval>& out, double mergeGap = 1e-6) const;

private:
    std::vector<Box> mBoxes;
    struct EmbreeState;
    std::unique_ptr<EmbreeState> mEmbree;
};

/// The slab interval of a ray with a box, clipped to [tnear, tfar]; false if empty.
bool clipRayToBox(const Box& b, const Vec3d& org, const Vec3d& dir, double tnear, double tfar,
                  double& t0, double& t1);

} // namespace render
} // namespace tsvdb
