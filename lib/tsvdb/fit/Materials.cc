// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/Materials.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <openvdb/tools/Prune.h>
#include <openvdb/tree/LeafManager.h>

#include <algorithm>
#include <cmath>
#include <memory>
#include <numeric>

namespace tsvdb {
namespace fit {

namespace {

using openvdb::Coord;
using MaskLeaf = openvdb::MaskTree::LeafNodeType;
constexpr uint32_t kLeafVoxels = MaskLeaf::SIZE; // 512
constexpr uint32_t kNone = ~uint32_t(0);

/// Reads one grid's channels at voxels, scaled by 1 / range (one per thread).
struct ValueReader {
    virtual ~ValueReader() = default;
    virtual void read(const Coord& ijk, double* out) = 0;
    int channels = 1;
};

template <typename GridT> struct TypedReader : ValueReader {
    TypedReader(const GridT& g, double scale) : acc(g.getConstAccessor()), s(scale)
    {
        channels = openvdb::VecTraits<typename GridT::ValueType>::Size;
    }
    void read(const Coord& ijk, double* out) override
    {
        const auto v = acc.getValue(ijk);
        if constexpr (openvdb::VecTraits<typename GridT::ValueType>::IsVec) {
            for (int c = 0; c < 3; ++c) out[c] = double(v[c]) * s;
        } else {
            out[0] = double(v) * s;
        }
    }
    typename GridT::ConstAccessor acc;
    double s;
};

std::unique_ptr<ValueReader> readerFor(const openvdb::GridBase& g, double range)
{
    const double s = 1.0 / range;
    if (const auto* f = dynamic_cast<const openvdb::FloatGrid*>(&g)) return std::make_unique<TypedReader<openvdb::FloatGrid>>(*f, s);
    if (const auto* d = dynamic_cast<const openvdb::DoubleGrid*>(&g)) return std::make_unique<TypedReader<openvdb::DoubleGrid>>(*d, s);
    if (const auto* v = dynamic_cast<const openvdb::Vec3SGrid*>(&g)) return std::make_unique<TypedReader<openvdb::Vec3SGrid>>(*v, s);
    throw ValueError("grid '" + g.getName() + "' has unsupported value type " + g.valueType() +
                     " for a material split (supported: float, double, vec3s)");
}

/// Voxel ids (leaf index * 512 + offset in the leaf) of face neighbours, through the leaf
/// indices stored at the leaves' origins.
struct NeighbourIds {
    explicit NeighbourIds(const openvdb::Int32Tree& leafIndex) : acc(leafIndex) {}
    /// The id of voxel @a q, a face neighbour of voxel @a p of leaf @a li; kNone when no leaf
    /// of the topology holds @a q.
    uint32_t operator()(size_t li, const Coord& p, const Coord& q)
    {
        const int32_t lj = (q & ~7) == (p & ~7) ? int32_t(li) : acc.getValue(q & ~7);
        return lj < 0 ? kNone : uint32_t(lj) * kLeafVoxels + MaskLeaf::coordToOffset(q);
    }
    openvdb::tree::ValueAccessor<const openvdb::Int32Tree> acc;
};

uint32_t findRoot(std::vector<uint32_t>& parent, uint32_t x)
{
    while (parent[x] != x) {
        parent[x] = parent[parent[x]]; // path halving
        x = parent[x];
    }
    return x;
}

/// Join the sets of @a a and @a b; the smaller id is the root, so the roots (and everything
/// derived from them) do not depend on the order of the joins.
void unite(std::vector<uint32_t>& parent, uint32_t a, uint32_t b)
{
    a = findRoot(parent, a);
    b = findRoot(parent, b);
    if (a == b) return;
    if (a < b) parent[b] = a;
    else parent[a] = b;
}

} // namespace

MaterialSplit segmentMaterials(const openvdb::GridCPtrVec& grids, const std::vector<double>& ranges,
                               const openvdb::MaskTree& topology, const MaterialOptions& options)
{
    if (ranges.size() != grids.size()) throw ValueError("segmentMaterials: one value range per grid");
    for (double r : ranges)
        if (!(r > 0.0) || !std::isfinite(r)) throw ValueError("segmentMaterials: a value range is not positive");
    for (const auto& g : grids) readerFor(*g, 1.0); // the type check, before any work

    openvdb::MaskTree voxels(topology);
    voxels.voxelizeActiveTiles();
    std::vector<const MaskLeaf*> leaves;
    leaves.reserve(voxels.leafCount());
    for (auto it = voxels.cbeginLeaf(); it; ++it) leaves.push_back(&*it);
    if (uint64_t(leaves.size()) * kLeafVoxels >= uint64_t(kNone))
        throw ValueError("segmentMaterials: more than 8M leaves");
    // The leaf index of each leaf, at its origin, for the neighbours' ids.
    openvdb::Int32Tree leafIndex(-1);
    for (size_t i = 0; i < leaves.size(); ++i) leafIndex.setValueOn(leaves[i]->origin(), int32_t(i));

    // Per voxel, bit a: joined to its +a neighbour (both in the topology, no jump between them).
    const size_t nv = leaves.size() * kLeafVoxels;
    std::vector<uint8_t> joined(nv, 0);
    util::forRange(leaves.size(), options.threaded, 16, [&](size_t begin, size_t end) {
        std::vector<std::unique_ptr<ValueReader>> readers;
        int total = 0;
        for (size_t g = 0; g < grids.size(); ++g) {
            readers.push_back(readerFor(*grids[g], ranges[g]));
            total += readers.back()->channels;
        }
        openvdb::tree::ValueAccessor<const openvdb::MaskTree> acc(voxels);
        std::vector<double> here(static_cast<size_t>(total)), there(static_cast<size_t>(total));
        auto readAll = [&](const Coord& p, double* out) {
            for (auto& r : readers) {
                r->read(p, out);
                out += r->channels;
            }
        };
        for (size_t li = begin; li < end; ++li) {
            const MaskLeaf& leaf = *leaves[li];
            for (auto it = leaf.cbeginValueOn(); it; ++it) {
                const Coord p = it.getCoord();
                readAll(p, here.data());
                uint8_t bits = 0;
                for (int a = 0; a < 3; ++a) {
                    Coord q = p;
                    ++q[a];
                    if (!acc.isValueOn(q)) continue;
                    readAll(q, there.data());
                    bool near = true;
                    for (int c = 0; c < total && near; ++c) near = std::abs(here[size_t(c)] - there[size_t(c)]) < options.jump;
                    if (near) bits |= uint8_t(1u << a);
                }
                joined[li * kLeafVoxels + it.pos()] = bits;
            }
        }
    });

    // Connected regions: union-find over the joins, serial (the roots are the least ids).
    std::vector<uint32_t> parent(nv);
    std::iota(parent.begin(), parent.end(), 0u);
    {
        NeighbourIds neighbour(leafIndex);
        for (size_t li = 0; li < leaves.size(); ++li) {
            const MaskLeaf& leaf = *leaves[li];
            for (auto it = leaf.cbeginValueOn(); it; ++it) {
                const uint32_t id = uint32_t(li * kLeafVoxels + it.pos());
                const uint8_t bits = joined[id];
                if (!bits) continue;
                const Coord p = it.getCoord();
                for (int a = 0; a < 3; ++a) {
                    if (!(bits & (1u << a))) continue;
                    Coord q = p;
                    ++q[a];
                    unite(parent, id, neighbour(li, p, q)); // joined: q is in the topology
                }
            }
        }
    }
    joined.clear();
    joined.shrink_to_fit();

    // Regions numbered by their least voxel id (the first voxel in leaf order).
    std::vector<uint32_t> region(nv, kNone);
    std::vector<uint64_t> size;
    for (size_t li = 0; li < leaves.size(); ++li)
        for (auto it = leaves[li]->cbeginValueOn(); it; ++it) {
            const uint32_t id = uint32_t(li * kLeafVoxels + it.pos());
            const uint32_t root = findRoot(parent, id);
            if (root == id) {
                region[id] = uint32_t(size.size());
                size.push_back(0);
            }
            region[id] = region[root]; // the root comes first: it is the least id
            ++size[region[id]];
        }
    parent.clear();
    parent.shrink_to_fit();

    MaterialSplit out;
    out.regions = size.size();
    uint64_t total = 0, inLarge = 0;
    std::vector<uint32_t> large;
    for (uint32_t r = 0; r < uint32_t(size.size()); ++r) {
        total += size[r];
        if (size[r] >= options.minVoxels) {
            inLarge += size[r];
            large.push_back(r);
        }
    }
    out.largeRegions = large.size();
    out.coverage = total ? double(inLarge) / double(total) : 0.0;
    // The faces between regions, and of them those between two large ones (the material
    // interfaces a split removes from the fit).
    NeighbourIds neighbour(leafIndex);
    {
        std::vector<uint8_t> isLarge(size.size(), 0);
        for (uint32_t r : large) isLarge[r] = 1;
        for (size_t li = 0; li < leaves.size(); ++li)
            for (auto it = leaves[li]->cbeginValueOn(); it; ++it) {
                const uint32_t r = region[li * kLeafVoxels + it.pos()];
                const Coord p = it.getCoord();
                for (int a = 0; a < 3; ++a) {
                    Coord q = p;
                    ++q[a];
                    const uint32_t qid = neighbour(li, p, q);
                    const uint32_t rq = qid == kNone ? kNone : region[qid];
                    if (rq == kNone || rq == r) continue;
                    ++out.regionFaces;
                    if (isLarge[r] && isLarge[rq]) ++out.interfaceFaces;
                }
            }
    }
    const double interfaceShare = out.regionFaces ? double(out.interfaceFaces) / double(out.regionFaces) : 0.0;
    if (large.size() < 2 || out.coverage < options.minCoverage || interfaceShare < options.minInterfaceShare) return out;

    // At most kMaxMaterials: the largest regions (ties: the first), the rest join them.
    if (large.size() > size_t(model::kMaxMaterials)) {
        std::stable_sort(large.begin(), large.end(), [&](uint32_t a, uint32_t b) { return size[a] > size[b]; });
        large.resize(size_t(model::kMaxMaterials));
        std::sort(large.begin(), large.end());
    }
    // material[r]: 1 ... K for the kept regions, 0 while unassigned.
    std::vector<int> material(size.size(), 0);
    for (size_t k = 0; k < large.size(); ++k) material[large[k]] = int(k) + 1;

    // Small regions join the assigned region they share the most faces with (ties: the lower
    // material), pass by pass, so that a chain of small regions joins through its members.
    for (;;) {
        // (small region, material) pairs, one per shared face.
        std::vector<std::pair<uint32_t, int>> faces;
        for (size_t li = 0; li < leaves.size(); ++li)
            for (auto it = leaves[li]->cbeginValueOn(); it; ++it) {
                const uint32_t id = uint32_t(li * kLeafVoxels + it.pos());
                const uint32_t r = region[id];
                const Coord p = it.getCoord();
                for (int a = 0; a < 3; ++a)
                    for (int s = -1; s <= 1; s += 2) {
                        Coord q = p;
                        q[a] += s;
                        const uint32_t qid = neighbour(li, p, q);
                        if (qid == kNone || region[qid] == kNone) continue; // not in the topology
                        const int mq = material[region[qid]];
                        if (material[r] == 0 && mq != 0) faces.emplace_back(r, mq);
                    }
            }
        if (faces.empty()) break;
        std::sort(faces.begin(), faces.end());
        for (size_t i = 0; i < faces.size();) {
            const uint32_t r = faces[i].first;
            int best = 0;
            size_t bestCount = 0;
            while (i < faces.size() && faces[i].first == r) {
                size_t j = i;
                while (j < faces.size() && faces[j] == faces[i]) ++j;
                if (j - i > bestCount) {
                    bestCount = j - i;
                    best = faces[i].second;
                }
                i = j;
            }
            material[r] = best;
        }
    }
    // Small regions that touch no material (specks on their own) form one more, if room is left.
    int count = int(large.size());
    bool rest = false;
    for (uint32_t r = 0; r < uint32_t(size.size()); ++r)
        if (material[r] == 0) rest = true;
    if (rest) {
        if (count < model::kMaxMaterials) ++count;
        for (uint32_t r = 0; r < uint32_t(size.size()); ++r)
            if (material[r] == 0) material[r] = count;
    }

    out.count = count;
    out.voxels.assign(size_t(count), 0);
    out.labels = model::LabelTree::Ptr(new model::LabelTree(0));
    for (size_t li = 0; li < leaves.size(); ++li) {
        auto* leaf = out.labels->touchLeaf(leaves[li]->origin());
        for (auto it = leaves[li]->cbeginValueOn(); it; ++it) {
            const int m = material[region[li * kLeafVoxels + it.pos()]];
            leaf->setValueOn(it.pos(), uint8_t(m));
            ++out.voxels[size_t(m - 1)];
        }
    }
    openvdb::tools::prune(*out.labels);
    return out;
}

openvdb::MaskTree::Ptr materialMask(const model::LabelTree& labels, int label)
{
    openvdb::MaskTree::Ptr m(new openvdb::MaskTree(false));
    for (auto it = labels.cbeginValueOn(); it; ++it) {
        if (int(*it) != label) continue;
        if (it.isVoxelValue()) {
            m->setValueOn(it.getCoord());
        } else {
            openvdb::CoordBBox bb;
            it.getBoundingBox(bb);
            m->sparseFill(bb, true, true);
        }
    }
    openvdb::tools::prune(*m);
    return m;
}

namespace {

template <typename GridT> openvdb::GridBase::Ptr restrictTyped(const GridT& g, const openvdb::MaskTree& mask)
{
    typename GridT::Ptr out = GridT::create(g.background());
    out->setName(g.getName());
    out->setGridClass(g.getGridClass());
    out->setTransform(g.transform().copy());
    out->tree().topologyUnion(mask);
    out->tree().voxelizeActiveTiles();
    openvdb::tree::LeafManager<typename GridT::TreeType> lm(out->tree());
    lm.foreach([&g](typename GridT::TreeType::LeafNodeType& leaf, size_t) {
        auto acc = g.getConstAccessor();
        for (auto it = leaf.beginValueOn(); it; ++it) it.setValue(acc.getValue(it.getCoord()));
    });
    openvdb::tools::prune(out->tree());
    return out;
}

} // namespace

openvdb::GridBase::Ptr restrictToMask(const openvdb::GridBase& grid, const openvdb::MaskTree& mask)
{
    if (const auto* f = dynamic_cast<const openvdb::FloatGrid*>(&grid)) return restrictTyped(*f, mask);
    if (const auto* d = dynamic_cast<const openvdb::DoubleGrid*>(&grid)) return restrictTyped(*d, mask);
    if (const auto* v = dynamic_cast<const openvdb::Vec3SGrid*>(&grid)) return restrictTyped(*v, mask);
    throw ValueError("grid '" + grid.getName() + "' has unsupported value type " + grid.valueType());
}

} // namespace fit
} // namespace tsvdb
