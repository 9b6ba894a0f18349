// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/ActiveBlocks.h>

#include <tsvdb/Exception.h>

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

} // namespace model
} // namespace tsvdb
