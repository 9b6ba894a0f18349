// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/TSplineVolume.h>

#include <tsvdb/Exception.h>

#include <openvdb/math/Maps.h>
#include <tsvdb/util/Parallel.h>

#include <cmath>

namespace tsvdb {
namespace model {

TSplineVolume::TSplineVolume(const lattice::Coord& origin, int32_t rootSize,
                             const lattice::Coord& rootCounts)
    : mOrigin(origin), mRootSize(rootSize), mRootCounts(rootCounts)
{
    lattice::TLattice::checkDomain(origin, rootSize, rootCounts);
    setIndexToWorld(Mat4d::identity());
}

void TSplineVolume::setIndexToWorld(const Mat4d& m)
{
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j)
            if (!std::isfinite(m(i, j))) throw ValueError("transform has a non-finite entry");
    if (m(0, 3) != 0.0 || m(1, 3) != 0.0 || m(2, 3) != 0.0 || m(3, 3) != 1.0)
        throw ValueError("transform is not affine (projective column is not 0,0,0,1)");
    const openvdb::math::Mat3d lin = m.getMat3();
    const double det = lin.det();
    if (!(std::abs(det) > 1e-300)) throw ValueError("transform is singular");
    mIndexToWorld = m;
    mWorldToIndex = m.inverse();
    // world = index * L + t (row vectors) => index = (world - t) * L^-1; the Jacobian
    // d(index_i)/d(world_j) = (L^-1)_{j i}.
    mJacobian = lin.inverse().transpose();
}

void TSplineVolume::setTransform(const openvdb::math::Transform& xform)
{
    if (!xform.isLinear())
        throw ValueError("transform of type '" + xform.mapType() + "' is not linear (frustum "
                         "transforms are not supported)");
    setIndexToWorld(xform.baseMap()->getAffineMap()->getMat4());
}

openvdb::math::Transform::Ptr TSplineVolume::transform() const
{
    openvdb::math::MapBase::Ptr map(new openvdb::math::AffineMap(mIndexToWorld));
    return openvdb::math::Transform::Ptr(
        new openvdb::math::Transform(openvdb::math::simplify(openvdb::StaticPtrCast<openvdb::math::AffineMap>(map))));
}

bool TSplineVolume::isActiveAt(const Vec3d& p) const
{
    const lattice::IntBox d = domain();
    for (int a = 0; a < 3; ++a)
        if (!(p[a] >= d.lo[a] && p[a] <= d.hi[a])) return false;
    return mBlocks.empty() || mBlocks.isActiveAt(p);
}

size_t TSplineVolume::addAttribute(Attribute attr)
{
    if (mBlocks.materialCount() > 0)
        throw ValueError("attribute '" + attr.name() + "': the model has " + std::to_string(mBlocks.materialCount()) +
                         " materials, so an attribute needs a part per material");
    std::vector<Attribute> parts;
    parts.push_back(std::move(attr));
    return addAttribute(std::move(parts));
}

size_t TSplineVolume::addAttribute(std::vector<Attribute> parts)
{
    if (parts.empty()) throw ValueError("an attribute needs at least one part");
    const Attribute& first = parts.front();
    if (parts.size() != partCount())
        throw ValueError("attribute '" + first.name() + "' has " + std::to_string(parts.size()) + " parts; the model has " +
                         std::to_string(mBlocks.materialCount()) + " materials");
    for (const Attribute& a : parts) {
        const lattice::TLattice& lat = a.lattice();
        if (lat.origin() != mOrigin || lat.rootSize() != mRootSize || lat.rootCounts() != mRootCounts)
            throw ValueError("attribute '" + first.name() + "': lattice domain differs from the model's");
        if (a.name() != first.name() || a.type() != first.type() || a.background() != first.background() ||
            a.precision() != first.precision())
            throw ValueError("attribute '" + first.name() + "': its parts differ in name, type, background or precision");
    }
    if (findAttribute(first.name()) >= 0)
        throw ValueError("attribute '" + first.name() + "' already exists");
    mAttributes.push_back(std::move(parts));
    return mAttributes.size() - 1;
}

FitStats TSplineVolume::fitStats(size_t i) const
{
    const std::vector<Attribute>& parts = mAttributes.at(i);
    if (parts.size() == 1) return parts.front().fitStats();
    FitStats s;
    double meanSum = 0.0, sqSum = 0.0;
    s.toleranceReached = true;
    for (const Attribute& a : parts) {
        const FitStats& p = a.fitStats();
        if (!p.valid) return FitStats();
        if (!s.valid) {
            s = p;
            s.sampleCount = 0;
            s.controlPoints = 0;
            s.maxError = s.meanError = s.rmse = s.seconds = 0.0;
            s.iterations.clear();
            s.valid = true;
            s.toleranceReached = true;
        }
        s.valueMin = std::min(s.valueMin, p.valueMin);
        s.valueMax = std::max(s.valueMax, p.valueMax);
        s.sampleCount += p.sampleCount;
        s.controlPoints += p.controlPoints;
        s.maxError = std::max(s.maxError, p.maxError);
        meanSum += p.meanError * double(p.sampleCount);
        sqSum += p.rmse * p.rmse * double(p.sampleCount);
        s.toleranceReached = s.toleranceReached && p.toleranceReached;
        s.seconds += p.seconds;
        if (p.iterations.size() > s.iterations.size()) s.iterations = p.iterations; // the most rounds a part took
    }
    if (s.sampleCount) {
        s.meanError = meanSum / double(s.sampleCount);
        s.rmse = std::sqrt(sqSum / double(s.sampleCount));
    }
    return s;
}

int64_t TSplineVolume::findAttribute(const std::string& name) const
{
    for (size_t i = 0; i < mAttributes.size(); ++i)
        if (mAttributes[i].front().name() == name) return int64_t(i);
    return -1;
}

size_t TSplineVolume::attributeIndex(const std::string& name) const
{
    const int64_t i = findAttribute(name);
    if (i >= 0) return size_t(i);
    std::string have;
    for (const auto& a : mAttributes) have += (have.empty() ? "" : ", ") + a.front().name();
    throw LookupError("no attribute '" + name + "' (the model has: " + (have.empty() ? "none" : have) + ")");
}

void TSplineVolume::setMeta(const std::string& key, const std::string& value)
{
    for (auto& kv : mMeta)
        if (kv.first == key) {
            kv.second = value;
            return;
        }
    mMeta.emplace_back(key, value);
}

std::string TSplineVolume::meta(const std::string& key) const
{
    for (const auto& kv : mMeta)
        if (kv.first == key) return kv.second;
    return {};
}

void TSplineVolume::fillBackground(const Attribute& a, EvalResult& out) const
{
    out = EvalResult();
    for (int c = 0; c < a.channels(); ++c) out.value[c] = a.background()[size_t(c)];
}

bool TSplineVolume::evalIndex(size_t attr, const Vec3d& ijk, int order, EvalResult& out, bool masked) const
{
    const Attribute& a = partAt(attr, ijk);
    if (masked && !mBlocks.empty() && !mBlocks.isActiveAt(ijk)) {
        fillBackground(a, out);
        return false;
    }
    if (!(a.bricks() ? a.bricks()->eval(ijk, order, out) : a.field().eval(ijk, order, out))) {
        fillBackground(a, out);
        return false;
    }
    return true;
}

bool TSplineVolume::evalWorld(size_t attr, const Vec3d& xyz, int order, EvalResult& out, bool masked) const
{
    const bool inside = evalIndex(attr, worldToIndex(xyz), order, out, masked);
    if (inside && order > 0) toWorld(attribute(attr).channels(), order, out);
    return inside;
}

void TSplineVolume::toWorld(int nc, int order, EvalResult& out) const
{
    const auto& J = mJacobian; // J(i, j) = d index_i / d world_j
    for (int c = 0; c < nc; ++c) {
        double g[3];
        for (int j = 0; j < 3; ++j)
            g[j] = out.grad[c][0] * J(0, j) + out.grad[c][1] * J(1, j) + out.grad[c][2] * J(2, j);
        if (order >= 2) {
            static const int hi[3][3] = {{0, 3, 4}, {3, 1, 5}, {4, 5, 2}};
            static const int ra[6] = {0, 1, 2, 0, 0, 1}, rb[6] = {0, 1, 2, 1, 2, 2};
            const double* h = out.hess[c];
            double hw[6];
            for (int q = 0; q < 6; ++q) {
                double s = 0.0; // (J^T H J)_{ab}
                for (int i = 0; i < 3; ++i)
                    for (int k = 0; k < 3; ++k) s += J(i, ra[q]) * h[hi[i][k]] * J(k, rb[q]);
                hw[q] = s;
            }
            for (int q = 0; q < 6; ++q) out.hess[c][q] = hw[q];
        }
        for (int j = 0; j < 3; ++j) out.grad[c][j] = g[j];
    }
}

constexpr size_t kBatch = 256; // points per stack buffer in the batched paths

void TSplineVolume::evalWorldBatch(size_t attr, const Vec3d* xyz, size_t n, int order, EvalResult* out,
                                   bool masked, bool threaded) const
{
    const int nc = attribute(attr).channels();
    util::forChunks<kBatch>(n, threaded, [&](size_t first, size_t m) {
        Vec3d ijk[kBatch];
        for (size_t i = 0; i < m; ++i) ijk[i] = worldToIndex(xyz[first + i]);
        evalIndexBatch(attr, ijk, m, order, out + first, masked, false);
        if (order > 0)
            for (size_t i = 0; i < m; ++i) toWorld(nc, order, out[first + i]);
    });
}

void TSplineVolume::evalIndexBatch(size_t attr, const Vec3d* ijk, size_t n, int order, EvalResult* out,
                                   bool masked, bool threaded) const
{
    const Attribute& a = attribute(attr);
    const bool parts = partCount() > 1;
    util::forChunks<kBatch>(n, threaded, [&](size_t first, size_t m) {
        uint8_t inside[kBatch];
        if (parts) {
            // Point by point, each through its material's part (a batch may cross interfaces).
            for (size_t i = 0; i < m; ++i) {
                const Attribute& p = partAt(attr, ijk[first + i]);
                inside[i] = (p.bricks() ? p.bricks()->eval(ijk[first + i], order, out[first + i])
                                        : p.field().eval(ijk[first + i], order, out[first + i]))
                                ? 1
                                : 0;
            }
        } else if (const BrickField* b = a.bricks()) {
            for (size_t i = 0; i < m; ++i) inside[i] = b->eval(ijk[first + i], order, out[first + i]) ? 1 : 0;
        } else {
            a.field().evalBatch(ijk + first, m, order, out + first, inside);
        }
        for (size_t i = 0; i < m; ++i)
            if (!inside[i] || (masked && !mBlocks.empty() && !mBlocks.isActiveAt(ijk[first + i])))
                fillBackground(a, out[first + i]);
    });
}

void TSplineVolume::valuesIndex(size_t attr, const Vec3d* ijk, size_t n, double* values, bool masked,
                                bool threaded) const
{
    const int nc = attribute(attr).channels();
    util::forChunks<kBatch>(n, threaded, [&](size_t first, size_t m) {
        EvalResult r[kBatch];
        evalIndexBatch(attr, ijk + first, m, 0, r, masked, false);
        for (size_t i = 0; i < m; ++i)
            for (int c = 0; c < nc; ++c) values[(first + i) * size_t(nc) + size_t(c)] = r[i].value[c];
    });
}

void TSplineVolume::gradientsIndex(size_t attr, const Vec3d* ijk, size_t n, double* values,
                                   double* gradients, bool masked, bool threaded) const
{
    const int nc = attribute(attr).channels();
    util::forChunks<kBatch>(n, threaded, [&](size_t first, size_t m) {
        EvalResult r[kBatch];
        evalIndexBatch(attr, ijk + first, m, 1, r, masked, false);
        for (size_t i = 0; i < m; ++i)
            for (int c = 0; c < nc; ++c) {
                const size_t k = (first + i) * size_t(nc) + size_t(c);
                values[k] = r[i].value[c];
                for (int d = 0; d < 3; ++d) gradients[k * 3 + size_t(d)] = r[i].grad[c][d];
            }
    });
}

void domainFor(const openvdb::CoordBBox& voxels, int32_t rootSize, lattice::Coord& origin,
               lattice::Coord& rootCounts)
{
    if (voxels.empty()) throw ValueError("cannot make a domain for an empty voxel box");
    for (int a = 0; a < 3; ++a) {
        origin[a] = (voxels.min()[a] >> 3) * 8; // floor to a multiple of 8 (>> is arithmetic)
        const int64_t span = int64_t(voxels.max()[a]) - origin[a]; // the domain is closed
        rootCounts[a] = int32_t(std::max<int64_t>(1, (span + rootSize - 1) / rootSize));
    }
}

} // namespace model
} // namespace tsvdb
