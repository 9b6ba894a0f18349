// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/sample/ProceduralCloud.h>

#include <tsvdb/util/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace tsvdb {
namespace sample {

namespace {

uint64_t mix(uint64_t x)
{
    x ^= x >> 33;
    x *= 0xff51afd7ed558ccdull;
    x ^= x >> 33;
    x *= 0xc4ceb9fe1a85ec53ull;
    return x ^ (x >> 33);
}

/// Value noise in [0, 1]: hashed lattice values, quintic-smoothed trilinear interpolation.
double valueNoise(const openvdb::Vec3d& p, uint64_t seed)
{
    const double fx = std::floor(p[0]), fy = std::floor(p[1]), fz = std::floor(p[2]);
    const int64_t ix = int64_t(fx), iy = int64_t(fy), iz = int64_t(fz);
    auto smooth = [](double t) { return t * t * t * (t * (6 * t - 15) + 10); };
    const double tx = smooth(p[0] - fx), ty = smooth(p[1] - fy), tz = smooth(p[2] - fz);
    auto lattice = [&](int64_t x, int64_t y, int64_t z) {
        const uint64_t h = mix(seed ^ mix(uint64_t(x) * 0x9E3779B97F4A7C15ull ^ mix(uint64_t(y) + 0x632BE59BD9B4E019ull) ^
                                          mix(uint64_t(z) * 0x85EBCA77C2B2AE63ull)));
        return double(h >> 11) * (1.0 / 9007199254740992.0);
    };
    double v = 0.0;
    for (int c = 0; c < 8; ++c) {
        const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
        const double w = (dx ? tx : 1 - tx) * (dy ? ty : 1 - ty) * (dz ? tz : 1 - tz);
        v += w * lattice(ix + dx, iy + dy, iz + dz);
    }
    return v;
}

} // namespace

float ProceduralCloud::density(const openvdb::Vec3d& p) const
{
    const double s = double(size);
    // Lumpy envelope: a flattened ellipsoid plus a few large billows; negative outside.
    const openvdb::Vec3d c(0.5 * s, 0.42 * s, 0.5 * s);
    const openvdb::Vec3d d((p[0] - c[0]) / (0.42 * s), (p[1] - c[1]) / (0.3 * s), (p[2] - c[2]) / (0.36 * s));
    double envelope = 1.0 - d.lengthSqr();
    if (p[1] < c[1]) envelope -= 2.5 * (c[1] - p[1]) / s; // a flatter base
    // fBm from a quarter of the volume down to two voxels (voxel-scale detail).
    double fbm = 0.0, amp = 0.5, norm = 0.0;
    for (double wave = 0.25 * s; wave >= 2.0; wave *= 0.5) {
        fbm += amp * valueNoise(p / wave, seed + uint64_t(wave * 16));
        norm += amp;
        amp *= 0.6;
    }
    fbm /= norm;
    const double v = 2.2 * (envelope + 0.9 * (fbm - 0.5)) - 0.25;
    return float(std::clamp(v, 0.0, 1.0));
}

openvdb::FloatGrid::Ptr ProceduralCloud::makeGrid() const
{
    openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
    g->setName("density");
    g->setGridClass(openvdb::GRID_FOG_VOLUME);
    g->setTransform(openvdb::math::Transform::createLinearTransform(voxelSize));
    // Slabs of x in parallel, then written in order: the same grid for any thread count.
    std::vector<std::vector<float>> slabs(static_cast<size_t>(size));
    util::forRange(size_t(size), true, 1, [&](size_t b, size_t e) {
        for (size_t x = b; x < e; ++x) {
            slabs[x].resize(size_t(size) * size_t(size));
            for (int y = 0; y < size; ++y)
                for (int z = 0; z < size; ++z)
                    slabs[x][size_t(y) * size_t(size) + size_t(z)] =
                        density(openvdb::Vec3d(double(x), double(y), double(z)));
        }
    });
    auto acc = g->getAccessor();
    for (int x = 0; x < size; ++x)
        for (int y = 0; y < size; ++y)
            for (int z = 0; z < size; ++z) {
                const float v = slabs[size_t(x)][size_t(y) * size_t(size) + size_t(z)];
                if (v > 0.0f) acc.setValue(openvdb::Coord(x, y, z), v);
            }
    return g;
}

} // namespace sample
} // namespace tsvdb
