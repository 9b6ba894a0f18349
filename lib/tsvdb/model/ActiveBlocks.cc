// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/ActiveBlocks.h>

#include <tsvdb/Exception.h>

#include <openvdb/tools/Prune.h>

#include <algorithm>

namespace tsvdb {
namespace model {

ActiveBlocks::ActiveBlocks(int log2BlockSize) : mLog2(log2BlockSize), mTree(new openvdb::MaskTree(false))
{
    if (log2BlockSize < 0 || log2BlockSize > 12)
        throw ValueError("active block size 2^" + std::to_string(log2BlockSize) + " is out of range");
}

std::vector<openvdb::Coord> ActiveBlocks::sortedBlocks() const
{
    std::vector<Coord> out;
    out.reserve(count());
    for (auto it = mTree->cbeginValueOn(); it; ++it) {
        if (it.isVoxelValue()) {
            out.push_back(it.getCoord());
        } else {
            openvdb::CoordBBox bb;
            it.getBoundingBox(bb);
            for (auto c = bb.begin(); c; ++c) out.push_back(*c);
        }
    }
    std::sort(out.begin(), out.end(), [](const Coord& a, const Coord& b) {
        return a[0] != b[0] ? a[0] < b[0] : a[1] != b[1] ? a[1] < b[1] : a[2] < b[2];
    });
    return out;
}

void ActiveBlocks::setFromVoxels(const openvdb::MaskTree& voxels)
{
    if (mLog2 != 3) throw ValueError("a voxel mask needs blocks of 8^3 voxels (VDB leaves)");
    setFromTopology(voxels); // resets the voxel mask
    openvdb::MaskTree::Ptr v(new openvdb::MaskTree(false));
    v->topologyUnion(voxels);
    openvdb::tools::prune(*v); // full blocks become active tiles: only partial ones are leaves
    if (v->leafCount() > 0) mVoxels = std::move(v);
}

void ActiveBlocks::setVoxelMask(openvdb::MaskTree::Ptr voxels)
{
    if (!voxels) {
        mVoxels.reset();
        return;
    }
    if (mLog2 != 3) throw ValueError("a voxel mask needs blocks of 8^3 voxels (VDB leaves)");
    ActiveBlocks check(mLog2);
    check.setFromTopology(*voxels);
    if (!(check.sortedBlocks() == sortedBlocks()))
        throw ValueError("the voxel mask's blocks differ from the active blocks");
    openvdb::tools::prune(*voxels);
    mVoxels = voxels->leafCount() > 0 ? std::move(voxels) : nullptr;
}

uint64_t ActiveBlocks::activeVoxelCount() const
{
    if (mVoxels) return uint64_t(mVoxels->activeVoxelCount());
    return uint64_t(count()) << (3 * mLog2);
}

} // namespace model
} // namespace tsvdb
