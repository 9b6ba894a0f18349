// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/sample/ProceduralVolume.h>

#include <algorithm>
#include <cmath>

namespace tsvdb {
namespace sample {

namespace {
struct Geometry {
    double lo, hi;            // block [lo, hi]^3
    openvdb::Vec3d centre;    // sphere
    double radius;
    double slabLo, slabHi;    // slab lo <= z <= hi inside the block, outside the sphere
};
Geometry geometry(int n)
{
    Geometry g;
    g.lo = 0.15 * n + 0.3;
    g.hi = 0.85 * n - 0.3;
    g.centre = openvdb::Vec3d(0.45 * n, 0.5 * n, 0.55 * n);
    g.radius = 0.2 * n;
    g.slabLo = 0.22 * n + 0.4;
    g.slabHi = 0.3 * n + 0.4;
    return g;
}
bool inBlock(const Geometry& g, const openvdb::Vec3d& p)
{
    return p[0] >= g.lo && p[0] <= g.hi && p[1] >= g.lo && p[1] <= g.hi && p[2] >= g.lo && p[2] <= g.hi;
}
bool inSphere(const Geometry& g, const openvdb::Vec3d& p) { return (p - g.centre).length() <= g.radius; }
bool inSlab(const Geometry& g, const openvdb::Vec3d& p) { return p[2] >= g.slabLo && p[2] <= g.slabHi; }
} // namespace

float ProceduralVolume::opacity(const openvdb::Vec3d& p) const
{
    const Geometry g = geometry(size);
    if (!inBlock(g, p)) return 0.0f;
    if (inSphere(g, p)) return 0.9f;
    if (inSlab(g, p)) return 0.35f;
    // Smoothly varying matrix material.
    const double u = (p[0] - g.lo) / (g.hi - g.lo);
    return float(0.55 + 0.15 * std::sin(3.0 * u) * std::cos(2.0 * (p[1] - g.lo) / (g.hi - g.lo)));
}

openvdb::Vec3s ProceduralVolume::colour(const openvdb::Vec3d& p) const
{
    const Geometry g = geometry(size);
    if (!inBlock(g, p)) return openvdb::Vec3s(0.0f);
    if (inSphere(g, p)) {
        // Particle material: warm, with a smooth radial shading.
        const double r = (p - g.centre).length() / g.radius;
        return openvdb::Vec3s(1.0f, float(0.25 + 0.2 * r * r), 0.1f);
    }
    if (inSlab(g, p)) return openvdb::Vec3s(0.1f, 0.3f, 0.9f);
    const double s = 1.0 / (g.hi - g.lo);
    const double x = (p[0] - g.lo) * s, y = (p[1] - g.lo) * s, z = (p[2] - g.lo) * s;
    const double blob = std::exp(-((x - 0.7) * (x - 0.7) + (y - 0.3) * (y - 0.3) + (z - 0.7) * (z - 0.7)) / 0.05);
    return openvdb::Vec3s(float(0.2 + 0.5 * x), float(0.6 + 0.3 * blob), float(0.3 + 0.4 * y * z));
}

double ProceduralVolume::interfaceDistance(const openvdb::Vec3d& p) const
{
    const Geometry g = geometry(size);
    // Block surface (distance to the box boundary, inside or outside).
    double dBlock;
    {
        openvdb::Vec3d q;
        double outside = 0.0, inside = 1e300;
        for (int a = 0; a < 3; ++a) {
            const double d = std::max(g.lo - p[a], p[a] - g.hi);
            outside += d > 0 ? d * d : 0.0;
            inside = std::min(inside, -d);
        }
        dBlock = outside > 0 ? std::sqrt(outside) : inside;
    }
    double d = dBlock;
    if (inBlock(g, p) || dBlock < 2.0) {
        d = std::min(d, std::abs((p - g.centre).length() - g.radius));
        if (!inSphere(g, p)) d = std::min(d, std::min(std::abs(p[2] - g.slabLo), std::abs(p[2] - g.slabHi)));
    }
    return d;
}

openvdb::GridPtrVec ProceduralVolume::makeGrids() const
{
    openvdb::FloatGrid::Ptr op = openvdb::FloatGrid::create(0.0f);
    openvdb::Vec3SGrid::Ptr cd = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
    op->setName("opacity");
    cd->setName("Cd");
    op->setGridClass(openvdb::GRID_FOG_VOLUME);
    const auto xform = openvdb::math::Transform::createLinearTransform(voxelSize);
    op->setTransform(xform);
    cd->setTransform(xform->copy());
    auto oa = op->getAccessor();
    auto ca = cd->getAccessor();
    for (int k = 0; k < size; ++k)
        for (int j = 0; j < size; ++j)
            for (int i = 0; i < size; ++i) {
                const openvdb::Vec3d p(i, j, k);
                const float o = opacity(p);
                if (o <= 0.0f) continue;
                oa.setValue(openvdb::Coord(i, j, k), o);
                ca.setValue(openvdb::Coord(i, j, k), colour(p));
            }
    return {op, cd};
}

} // namespace sample
} // namespace tsvdb
