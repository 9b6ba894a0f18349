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
    mLabels.reset();
    mMaterials = 0;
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

void ActiveBlocks::installLabels(LabelTree::Ptr labels, int count)
{
    if (mLog2 != 3) throw ValueError("material labels need blocks of 8^3 voxels (VDB leaves)");
    if (count < 1 || count > kMaxMaterials)
        throw ValueError("material count " + std::to_string(count) + " is outside 1 ... " +
                         std::to_string(kMaxMaterials));
    for (auto it = labels->cbeginValueOn(); it; ++it)
        if (*it == 0 || int(*it) > count)
        {
            const Coord c = it.getCoord();
            throw ValueError("material label " + std::to_string(int(*it)) + " at [" + std::to_string(c[0]) + "," +
                             std::to_string(c[1]) + "," + std::to_string(c[2]) + "] is outside 1 ... " +
                             std::to_string(count));
        }
    // Inactive voxels and tiles read 0, so labelAt needs no activity test; uniform blocks
    // become tiles.
    for (auto it = labels->beginValueOff(); it; ++it) it.setValue(0);
    labels->root().setBackground(0, true);
    openvdb::tools::prune(*labels);
    openvdb::MaskTree::Ptr v(new openvdb::MaskTree(*labels, false, openvdb::TopologyCopy()));
    openvdb::tools::prune(*v);
    mVoxels = v->leafCount() > 0 ? std::move(v) : nullptr;
    mLabels = std::move(labels);
    mMaterials = count;
}

void ActiveBlocks::setLabels(const LabelTree& labels, int count)
{
    openvdb::MaskTree mask(labels, false, openvdb::TopologyCopy());
    setFromTopology(mask); // resets the voxel mask and the labels
    installLabels(LabelTree::Ptr(new LabelTree(labels)), count);
}

void ActiveBlocks::setLabelsForBlocks(LabelTree::Ptr labels, int count)
{
    if (!labels) throw ValueError("no material labels");
    ActiveBlocks check(mLog2);
    check.setFromTopology(*labels);
    if (!(check.sortedBlocks() == sortedBlocks()))
        throw ValueError("the material labels' blocks differ from the active blocks");
    installLabels(std::move(labels), count);
}

bool ActiveBlocks::sameLabels(const ActiveBlocks& o) const
{
    if (bool(mLabels) != bool(o.mLabels)) return false;
    if (!mLabels) return true;
    if (!mLabels->hasSameTopology(*o.mLabels)) return false;
    for (auto it = mLabels->cbeginValueOn(); it; ++it)
        if (o.mLabels->getValue(it.getCoord()) != *it) return false;
    return true;
}

uint64_t ActiveBlocks::activeVoxelCount() const
{
    if (mVoxels) return uint64_t(mVoxels->activeVoxelCount());
    return uint64_t(count()) << (3 * mLog2);
}

} // namespace model
} // namespace tsvdb
