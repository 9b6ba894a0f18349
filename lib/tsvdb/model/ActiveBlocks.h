// SPDX-License-Identifier: Apache-2.0
/// @file ActiveBlocks.h
/// @brief The active-block mask of a model: which blocks (by default VDB leaf nodes, 8^3
/// voxels) hold data. Outside them the model equals the background value.
///
/// Stored as an OpenVDB MaskTree in which one "voxel" stands for one block, so membership is a
/// sparse-tree lookup and huge sparse domains cost memory only where blocks are active.
///
/// Optionally it also holds a voxel mask: which voxels of the active blocks hold data, where
/// some blocks are only partly active (a cropped, thresholded or masked volume: the inactive
/// voxels of a VDB leaf). The model then equals the background at every inactive voxel, as
/// the source does, and the fit is free there instead of having to reproduce a step to the
/// background at every mask edge. The voxel mask is a voxel-level MaskTree in which full
/// blocks are active tiles and only partial blocks are leaves (block size 8, a VDB leaf).
///
/// Optionally, in place of a plain voxel mask, it holds material labels: per voxel of the
/// active blocks the material (1 ... materialCount()) whose part of each attribute holds the
/// value there, 0 where no material does (the model is the background there, as outside a
/// voxel mask). A model of materials fits every material on its own (FitOptions::materials):
/// a step between two materials then costs no control points, where a single C2 spline needs
/// 1-voxel cells on either side of it. The labels are a tree of bytes in which a block of one
/// material is an active tile and only blocks of several materials (or partly unlabelled)
/// are leaves; the voxel mask is then the labelled voxels.
#pragma once

#include <openvdb/openvdb.h>

#include <cstdint>
#include <vector>

namespace tsvdb {
namespace model {

/// Per-voxel material labels (uint8: 0 none, 1 ... 255 a material).
using LabelTree = openvdb::tree::Tree4<uint8_t, 5, 4, 3>::Type;

/// The most materials a model holds (labels are bytes, 0 is "none").
constexpr int kMaxMaterials = 255;

class ActiveBlocks {
public:
    using Coord = openvdb::Coord;

    /// @param log2BlockSize block edge is 2^log2BlockSize voxels (3 = VDB leaf nodes)
    explicit ActiveBlocks(int log2BlockSize = 3);
    ActiveBlocks(const ActiveBlocks& o)
        : mLog2(o.mLog2), mTree(new openvdb::MaskTree(*o.mTree)),
          mVoxels(o.mVoxels ? new openvdb::MaskTree(*o.mVoxels) : nullptr),
          mLabels(o.mLabels ? new LabelTree(*o.mLabels) : nullptr), mMaterials(o.mMaterials)
    {
    }
    ActiveBlocks(ActiveBlocks&&) = default;
    ActiveBlocks& operator=(const ActiveBlocks& o)
    {
        if (this != &o) {
            mLog2 = o.mLog2;
            mTree.reset(new openvdb::MaskTree(*o.mTree));
            mVoxels.reset(o.mVoxels ? new openvdb::MaskTree(*o.mVoxels) : nullptr);
            mLabels.reset(o.mLabels ? new LabelTree(*o.mLabels) : nullptr);
            mMaterials = o.mMaterials;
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

    /// Mark a block active (as a whole: this drops the voxel mask and the labels, which
    /// would no longer cover every active block).
    void setActive(const Coord& block)
    {
        mTree->setValueOn(block);
        mVoxels.reset();
        mLabels.reset();
        mMaterials = 0;
    }
    bool isActive(const Coord& block) const { return mTree->isValueOn(block); }
    /// Whether voxel @a ijk holds data: it lies in an active block and, with a voxel mask,
    /// is active in it.
    bool isVoxelActive(const Coord& ijk) const
    {
        return mVoxels ? mVoxels->isValueOn(ijk) : mTree->isValueOn(blockOf(ijk));
    }
    /// Whether the voxel nearest to index-space point @a p holds data (isVoxelActive).
    bool isActiveAt(const openvdb::Vec3d& p) const { return isVoxelActive(openvdb::Coord::round(p)); }

    /// @name Materials
    /// @{
    /// Set the blocks, the voxel mask and the material labels from @a labels: its active
    /// voxels and tiles (each with a label in 1 ... @a count) are the voxels that hold data.
    /// @throw ValueError for a block size other than 8, a count outside 1 ... kMaxMaterials,
    /// or an active label of 0 or above @a count.
    void setLabels(const LabelTree& labels, int count);
    /// Install labels for the current blocks (as the file reader does): the voxel mask
    /// becomes their active voxels. @throw ValueError as setLabels, or if a label lies outside
    /// the active blocks or an active block holds none.
    void setLabelsForBlocks(LabelTree::Ptr labels, int count);
    /// Materials of the model; 0: no labels (one field per attribute).
    int materialCount() const { return mMaterials; }
    /// The labels (uniform blocks as active tiles, mixed ones as leaves); null without materials.
    const LabelTree* labels() const { return mLabels.get(); }
    /// The material (1 ... materialCount()) at voxel @a ijk; 0 where no material is (outside
    /// the labelled voxels, and always without materials).
    int labelAt(const Coord& ijk) const { return mLabels ? int(mLabels->getValue(ijk)) : 0; }
    /// Blocks holding more than one label (the label tree's leaves); 0 without materials.
    size_t mixedBlockCount() const { return mLabels ? size_t(mLabels->leafCount()) : 0; }
    /// @}

    /// Set the blocks, and the voxel mask, from the active voxels and tiles of @a voxels.
    /// The voxel mask is kept only where some active block is partly inactive.
    /// @throw ValueError if the block size is not 8 (a VDB leaf).
    void setFromVoxels(const openvdb::MaskTree& voxels);
    /// Install a voxel mask for the current blocks (as the file reader does): @a voxels'
    /// active voxels must lie in active blocks, and each active block must hold one.
    /// @throw ValueError otherwise, or if the block size is not 8.
    void setVoxelMask(openvdb::MaskTree::Ptr voxels);
    bool hasVoxelMask() const { return bool(mVoxels); }
    /// The voxel mask (full blocks as active tiles, partial blocks as leaves); null if none.
    const openvdb::MaskTree* voxelMask() const { return mVoxels.get(); }
    /// The mask of the voxels of block @a b that hold data, if the block is partial; null
    /// if the block is inactive or every voxel of it is active.
    const openvdb::MaskTree::LeafNodeType* partialBlock(const Coord& b) const
    {
        return mVoxels ? mVoxels->probeConstLeaf(blockBox(b).min()) : nullptr;
    }
    /// Blocks that are only partly active (the voxel mask's leaves); 0 without a voxel mask.
    size_t partialBlockCount() const { return mVoxels ? size_t(mVoxels->leafCount()) : 0; }
    /// Voxels that hold data: the voxel mask's active voxels, or all voxels of the blocks.
    uint64_t activeVoxelCount() const;

    /// Mark every block that contains an active voxel or tile of @a tree.
    template <typename TreeT> void setFromTopology(const TreeT& tree);

    size_t count() const { return size_t(mTree->activeVoxelCount()); }
    bool empty() const { return mTree->empty(); }
    /// Active blocks in ascending (x, y, z) order.
    std::vector<Coord> sortedBlocks() const;
    const openvdb::MaskTree& tree() const { return *mTree; }

    bool operator==(const ActiveBlocks& o) const
    {
        return mLog2 == o.mLog2 && sortedBlocks() == o.sortedBlocks() && bool(mVoxels) == bool(o.mVoxels) &&
               (!mVoxels || (mVoxels->hasSameTopology(*o.mVoxels) &&
                             mVoxels->activeVoxelCount() == o.mVoxels->activeVoxelCount())) &&
               mMaterials == o.mMaterials && sameLabels(o);
    }

private:
    bool sameLabels(const ActiveBlocks& o) const;
    /// Check @a labels against @a count and install them with the voxel mask they imply.
    void installLabels(LabelTree::Ptr labels, int count);

    int mLog2;
    openvdb::MaskTree::Ptr mTree;   // never null
    openvdb::MaskTree::Ptr mVoxels; // null: every voxel of an active block holds data
    std::shared_ptr<LabelTree> mLabels; // null: no materials
    int mMaterials = 0;
};

template <typename TreeT> void ActiveBlocks::setFromTopology(const TreeT& tree)
{
    mVoxels.reset();
    mLabels.reset();
    mMaterials = 0;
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
