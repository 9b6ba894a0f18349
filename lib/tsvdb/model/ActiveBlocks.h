// SPDX-License-Identifier: Apache-2.0
/// @file ActiveBlocks.h
/// @brief The active-block mask of a model: which blocks (by default VDB leaf nodes, 8^3
/// voxels) hold data. Outside them the model equals the background value.
///
/// Stored as an OpenVDB MaskTree in which one "voxel" stands for one block, so membership is a
/// sparse-tree lookup and huge sparse domains cost memory only where blocks are active.
#pragma once

#include <openvdb/openvdb.h>

#include <cstdint>
#include <vector>

namespace tsvdb {
namespace model {

class ActiveBlocks {
public:
    using Coord = openvdb::Coord;

    /// @param log2BlockSize block edge is 2^log2BlockSize voxels (3 = VDB leaf nodes)
    explicit ActiveBlocks(int log2BlockSize = 3);
    ActiveBlocks(const ActiveBlocks& o) : mLog2(o.mLog2), mTree(new openvdb::MaskTree(*o.mTree)) {}
    ActiveBlocks(ActiveBlocks&&) = default;
    ActiveBlocks& operator=(const ActiveBlocks& o)
    {
        if (this != &o) {
            mLog2 = o.mLog2;
            mTree.reset(new openvdb::MaskTree(*o.mTree));
        }
        return *this;
    }
    ActiveBlocks& operator=(ActiveBlocks&&) = default;

    int log2BlockSize() const { return mLog2; }
    int32_t blockSize() const { return int32_t(1) << mLog2; }

    /// Block coordinate of the block that contains voxel @a ijk.
    Coord blockOf(const Coord& ijk) const
    {
        return Coord(ijk[0] >> mLog2, ijk[1] >> mLog2, ijk[2] >> mLog2);
    }
    /// Voxel box covered by block @a b.
    openvdb::CoordBBox blockBox(const Coord& b) const
    {
        const int32_t s = blockSize();
        const Coord lo(b[0] * s, b[1] * s, b[2] * s);
        return openvdb::CoordBBox(lo, lo.offsetBy(blockSize() - 1));
    }

    void setActive(const Coord& block) { mTree->setValueOn(block); }
    bool isActive(const Coord& block) const { return mTree->isValueOn(block); }
    /// Whether the voxel nearest to index-space point @a p lies in an active block.
    bool isActiveAt(const openvdb::Vec3d& p) const
    {
        return isActive(blockOf(openvdb::Coord::round(p)));
    }

    /// Mark every block that contains an active voxel or tile of @a tree.
    template <typename TreeT> void setFromTopology(const TreeT& tree);

    size_t count() const { return size_t(mTree->activeVoxelCount()); }
    bool empty() const { return mTree->empty(); }
    /// Active blocks in ascending (x, y, z) order.
    std::vector<Coord> sortedBlocks() const;
    const openvdb::MaskTree& tree() const { return *mTree; }

    bool operator==(const ActiveBlocks& o) const
    {
        return mLog2 == o.mLog2 && sortedBlocks() == o.sortedBlocks();
    }

private:
    int mLog2;
    openvdb::MaskTree::Ptr mTree; // never null
};

template <typename TreeT> void ActiveBlocks::setFromTopology(const TreeT& tree)
{
    for (auto it = tree.cbeginLeaf(); it; ++it)
        if (!it->isEmpty()) {
            // A leaf may be larger than a block only if log2 < 3; iterate its active voxels then.
            if (mLog2 >= 3) {
                setActive(blockOf(it->origin()));
            } else {
                for (auto v = it->cbeginValueOn(); v; ++v) setActive(blockOf(v.getCoord()));
            }
        }
    for (auto it = tree.cbeginValueOn(); it; ++it) {
        if (it.isVoxelValue()) continue;
        openvdb::CoordBBox bb;
        it.getBoundingBox(bb);
        const Coord b0 = blockOf(bb.min()), b1 = blockOf(bb.max());
        mTree->sparseFill(openvdb::CoordBBox(b0, b1), true, true);
    }
}

} // namespace model
} // namespace tsvdb
