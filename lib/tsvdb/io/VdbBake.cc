// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/VdbBake.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>

namespace tsvdb {
namespace io {

openvdb::math::Transform::Ptr scaledTransform(const model::TSplineVolume& m, double scale)
{
    if (!(scale > 0.0) || !std::isfinite(scale)) throw ValueError("scale must be positive, got " + std::to_string(scale));
    openvdb::math::Mat4d s = openvdb::math::Mat4d::identity();
    s.setToScale(openvdb::Vec3d(1.0 / scale));
    const openvdb::math::Mat4d xf = s * m.indexToWorld(); // row vectors: index' -> index -> world
    openvdb::math::MapBase::Ptr map(new openvdb::math::AffineMap(xf));
    return openvdb::math::Transform::Ptr(
        new openvdb::math::Transform(openvdb::math::simplify(openvdb::StaticPtrCast<openvdb::math::AffineMap>(map))));
}

BakeTargets likeTargets(const model::TSplineVolume& m, const openvdb::GridBase& like)
{
    BakeTargets t;
    const openvdb::math::Transform& xf = like.transform();
    auto add = [&](const openvdb::Coord& ijk) {
        t.voxels.push_back(ijk);
        t.modelIndex.push_back(m.worldToIndex(xf.indexToWorld(ijk)));
    };
    auto visit = [&](const auto& tree) {
        for (auto it = tree.cbeginValueOn(); it; ++it) {
            if (it.isVoxelValue()) {
                add(it.getCoord());
            } else {
                openvdb::CoordBBox bb;
                it.getBoundingBox(bb);
                for (auto c = bb.begin(); c; ++c) add(*c);
            }
        }
    };
    if (auto g = dynamic_cast<const openvdb::FloatGrid*>(&like)) visit(g->tree());
    else if (auto d = dynamic_cast<const openvdb::DoubleGrid*>(&like)) visit(d->tree());
    else if (auto v = dynamic_cast<const openvdb::Vec3SGrid*>(&like)) visit(v->tree());
    else if (auto b = dynamic_cast<const openvdb::BoolGrid*>(&like)) visit(b->tree());
    else if (auto k = dynamic_cast<const openvdb::MaskGrid*>(&like)) visit(k->tree());
    else throw ValueError("reference grid '" + like.getName() + "' has unsupported type " + like.valueType());
    return t;
}

BakeTargets transformTargets(const model::TSplineVolume& m, const openvdb::math::Transform& xform,
                             const openvdb::CoordBBox& bbox, bool threaded)
{
    if (!xform.isLinear()) throw ValueError("bake: the output transform must be linear, got " + xform.mapType());
    const model::ActiveBlocks& ab = m.activeBlocks();
    const lattice::IntBox d = m.domain();
    std::vector<openvdb::CoordBBox> regions; // model voxel boxes, each owning the voxels nearest to it
    if (ab.empty())
        regions.emplace_back(openvdb::Coord(d.lo[0], d.lo[1], d.lo[2]), openvdb::Coord(d.hi[0] - 1, d.hi[1] - 1, d.hi[2] - 1));
    else
        for (const openvdb::Coord& b : ab.sortedBlocks()) regions.push_back(ab.blockBox(b));
    // Per region: the output voxels of its box's image (a model voxel box [lo, hi] covers index
    // [lo - 0.5, hi + 0.5]) whose model index point rounds into the region, so that each output
    // voxel belongs to one region, and lies in the domain (TSplineVolume::isActiveAt's test);
    // concatenated in region order (deterministic).
    const bool voxelMask = ab.hasVoxelMask();
    std::vector<BakeTargets> parts(regions.size());
    util::forRange(regions.size(), threaded, 16, [&](size_t b, size_t e) {
        for (size_t k = b; k < e; ++k) {
            const openvdb::CoordBBox& r = regions[k];
            openvdb::Vec3d lo(std::numeric_limits<double>::max()), hi(-std::numeric_limits<double>::max());
            for (int c = 0; c < 8; ++c) {
                const openvdb::Vec3d p((c & 1) ? r.max()[0] + 0.5 : r.min()[0] - 0.5,
                                       (c & 2) ? r.max()[1] + 0.5 : r.min()[1] - 0.5,
                                       (c & 4) ? r.max()[2] + 0.5 : r.min()[2] - 0.5);
                const openvdb::Vec3d q = xform.worldToIndex(m.indexToWorld(p));
                lo = openvdb::math::minComponent(lo, q);
                hi = openvdb::math::maxComponent(hi, q);
            }
            int64_t l[3], h[3]; // clamped in double first: a far-away image would overflow
            bool empty = false;
            for (int a = 0; a < 3; ++a) {
                l[a] = int64_t(std::clamp(std::floor(lo[a]), double(bbox.min()[a]), double(bbox.max()[a]) + 1.0));
                h[a] = int64_t(std::clamp(std::ceil(hi[a]), double(bbox.min()[a]) - 1.0, double(bbox.max()[a])));
                empty = empty || l[a] > h[a];
            }
            if (empty) continue;
            BakeTargets& t = parts[k];
            for (int64_t x = l[0]; x <= h[0]; ++x)
                for (int64_t y = l[1]; y <= h[1]; ++y)
                    for (int64_t z = l[2]; z <= h[2]; ++z) {
                        const openvdb::Coord ijk{int32_t(x), int32_t(y), int32_t(z)};
                        const openvdb::Vec3d p = m.worldToIndex(xform.indexToWorld(ijk));
                        if (!r.isInside(openvdb::Coord::round(p))) continue;
                        if (voxelMask && !ab.isActiveAt(p)) continue; // an inactive voxel of a partial block
                        bool inDomain = true; // as TSplineVolume::isActiveAt: the model is defined there
                        for (int a = 0; a < 3; ++a) inDomain = inDomain && p[a] >= d.lo[a] && p[a] <= d.hi[a];
                        if (!inDomain) continue;
                        t.voxels.push_back(ijk);
                        t.modelIndex.push_back(p);
                    }
        }
    });
    BakeTargets out;
    size_t n = 0;
    for (const auto& t : parts) n += t.voxels.size();
    out.voxels.reserve(n);
    out.modelIndex.reserve(n);
    for (const auto& t : parts) {
        out.voxels.insert(out.voxels.end(), t.voxels.begin(), t.voxels.end());
        out.modelIndex.insert(out.modelIndex.end(), t.modelIndex.begin(), t.modelIndex.end());
    }
    return out;
}

namespace {

BakeTargets scaledTargets(const model::TSplineVolume& m, double scale)
{
    BakeTargets t;
    const model::ActiveBlocks& ab = m.activeBlocks();
    const bool voxelMask = ab.hasVoxelMask();
    std::vector<openvdb::CoordBBox> regions; // model voxel boxes
    if (ab.empty()) {
        const lattice::IntBox d = m.domain();
        regions.emplace_back(openvdb::Coord(d.lo[0], d.lo[1], d.lo[2]), openvdb::Coord(d.hi[0] - 1, d.hi[1] - 1, d.hi[2] - 1));
    } else {
        for (const openvdb::Coord& b : ab.sortedBlocks()) regions.push_back(ab.blockBox(b));
    }
    // A model voxel box [lo, hi] covers index [lo - 0.5, hi + 0.5); output voxel ijk sits at
    // model index ijk / scale.
    for (const openvdb::CoordBBox& r : regions) {
        int32_t lo[3], hi[3];
        for (int a = 0; a < 3; ++a) {
            lo[a] = int32_t(std::ceil((r.min()[a] - 0.5) * scale - 1e-9));
            hi[a] = int32_t(std::ceil((r.max()[a] + 0.5) * scale - 1e-9)) - 1;
        }
        for (int32_t x = lo[0]; x <= hi[0]; ++x)
            for (int32_t y = lo[1]; y <= hi[1]; ++y)
                for (int32_t z = lo[2]; z <= hi[2]; ++z) {
                    const openvdb::Vec3d p(x / scale, y / scale, z / scale);
                    if (voxelMask && !ab.isActiveAt(p)) continue; // an inactive voxel of a partial block
                    t.voxels.emplace_back(x, y, z);
                    t.modelIndex.push_back(p);
                }
    }
    return t;
}

template <typename GridT> void setClass(GridT& g, const model::TSplineVolume& m, const std::string& name)
{
    const std::string cls = m.meta("grid." + name + ".class");
    if (!cls.empty()) g.setGridClass(openvdb::GridBase::stringToGridClass(cls));
}

} // namespace

openvdb::GridPtrVec bakeAttribute(const model::TSplineVolume& m, size_t attr, const BakeOptions& o)
{
    const model::Attribute& a = m.attribute(attr);
    const int ch = a.channels();
    openvdb::math::Transform::Ptr xform;
    BakeTargets t;
    if (o.like) {
        t = likeTargets(m, *o.like);
        xform = o.like->transform().copy();
    } else {
        xform = scaledTransform(m, o.scale);
        t = scaledTargets(m, o.scale);
    }
    const size_t n = t.voxels.size();
    const int order = o.gradient ? 1 : 0;
    std::vector<model::EvalResult> res(n);
    util::forChunks<4096>(n, o.threaded, [&](size_t first, size_t count) {
        m.evalIndexBatch(attr, t.modelIndex.data() + first, count, order, res.data() + first, /*masked=*/true,
                         /*threaded=*/false);
    });
    // Index-space gradient -> world: grad_world = J^-T grad_index, J = d(world)/d(index).
    const openvdb::math::Mat3d J = m.indexToWorld().getMat3();
    const openvdb::math::Mat3d Jinv = J.inverse();

    const model::FitStats& fs = a.fitStats();
    const double range = fs.valid && fs.valueMax > fs.valueMin ? fs.valueMax - fs.valueMin : 1.0;
    const double tol = (o.like || !(o.backgroundTolerance > 0.0)) ? -1.0 : o.backgroundTolerance * range;
    auto nearBackground = [&](const model::EvalResult& r) {
        if (tol < 0.0) return false;
        for (int c = 0; c < ch; ++c)
            if (std::abs(r.value[c] - a.background()[size_t(c)]) > tol) return false;
        return true;
    };

    openvdb::GridPtrVec out;
    const bool isDouble = m.meta("grid." + a.name() + ".value_type") == "double";
    if (ch == 1 && isDouble) {
        auto g = openvdb::DoubleGrid::create(a.background()[0]);
        auto acc = g->getAccessor();
        for (size_t i = 0; i < n; ++i)
            if (!nearBackground(res[i])) acc.setValue(t.voxels[i], res[i].value[0]);
        out.push_back(g);
    } else if (ch == 1) {
        auto g = openvdb::FloatGrid::create(float(a.background()[0]));
        auto acc = g->getAccessor();
        for (size_t i = 0; i < n; ++i)
            if (!nearBackground(res[i])) acc.setValue(t.voxels[i], float(res[i].value[0]));
        out.push_back(g);
    } else {
        auto g = openvdb::Vec3SGrid::create(
            openvdb::Vec3s(float(a.background()[0]), float(a.background()[1]), float(a.background()[2])));
        auto acc = g->getAccessor();
        for (size_t i = 0; i < n; ++i)
            if (!nearBackground(res[i]))
                acc.setValue(t.voxels[i], openvdb::Vec3s(float(res[i].value[0]), float(res[i].value[1]), float(res[i].value[2])));
        out.push_back(g);
    }
    out[0]->setName(a.name());
    out[0]->setTransform(xform);
    if (auto f = openvdb::GridBase::grid<openvdb::FloatGrid>(out[0])) setClass(*f, m, a.name());
    if (auto d = openvdb::GridBase::grid<openvdb::DoubleGrid>(out[0])) setClass(*d, m, a.name());

    if (o.gradient && ch == 1) {
        auto g = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
        g->setName(a.name() + "_gradient");
        g->setTransform(xform->copy());
        g->setVectorType(openvdb::VEC_COVARIANT);
        auto acc = g->getAccessor();
        for (size_t i = 0; i < n; ++i) {
            if (nearBackground(res[i])) continue;
            const openvdb::Vec3d gi(res[i].grad[0][0], res[i].grad[0][1], res[i].grad[0][2]);
            // Row-vector convention: world = index * J, so d/d(world) = Jinv * d/d(index).
            const openvdb::Vec3d gw = Jinv * gi;
            acc.setValue(t.voxels[i], openvdb::Vec3s(float(gw[0]), float(gw[1]), float(gw[2])));
        }
        out.push_back(g);
    }
    return out;
}

} // namespace io
} // namespace tsvdb
