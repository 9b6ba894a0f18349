// SPDX-License-Identifier: Apache-2.0
/// @file bench_eval.cc
/// @brief Random-point evaluation speed of a refined T-spline attribute against OpenVDB's
/// BoxSampler (trilinear) and QuadraticSampler on a dense FloatGrid of the same extent, in the
/// same process, one thread. Prints medians of several repetitions and the ratios.
///
/// usage: bench_eval [extent=128] [points=2000000] [reps=5]

#include <tsvdb/model/TSplineVolume.h>

#include <openvdb/openvdb.h>
#include <openvdb/tools/Interpolation.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <vector>

using namespace tsvdb;
using Clock = std::chrono::steady_clock;

namespace {
template <typename F> double seconds(F&& f)
{
    const auto t0 = Clock::now();
    f();
    return std::chrono::duration<double>(Clock::now() - t0).count();
}
double median(std::vector<double> v)
{
    std::sort(v.begin(), v.end());
    return v[v.size() / 2];
}
volatile double gSink = 0;
} // namespace

int main(int argc, char** argv)
{
    const int extent = argc > 1 ? std::atoi(argv[1]) : 128;
    const size_t npts = argc > 2 ? size_t(std::atoll(argv[2])) : 2000000;
    const int reps = argc > 3 ? std::atoi(argv[3]) : 5;
    openvdb::initialize();
    std::mt19937_64 rng(1);

    // Lattice: 8-voxel cells, refined to 2 voxels in a spherical shell (T-junctions around it).
    const int root = 16;
    lattice::TLattice lat(lattice::Coord(0), root, lattice::Coord(extent / root));
    lat.refineUniform(8);
    const char* uniform = std::getenv("TSVDB_BENCH_UNIFORM"); // diagnostic: no T-junctions
    if (uniform) lat.refineUniform(std::atoi(uniform));
    const double c = extent / 2.0, r0 = extent * 0.18, r1 = extent * 0.42;
    for (int level = 0; level < (uniform ? 0 : 2); ++level) {
        std::vector<int32_t> split;
        for (size_t n = 0; n < lat.nodes().size(); ++n) {
            const auto& nd = lat.nodes()[n];
            if (!nd.isLeaf() || nd.size < 4) continue;
            const double h = nd.size / 2.0;
            const double d = std::sqrt(std::pow(nd.origin[0] + h - c, 2) + std::pow(nd.origin[1] + h - c, 2) +
                                       std::pow(nd.origin[2] + h - c, 2));
            if (d > r0 - 1.8 * h && d < r1 + 1.8 * h) split.push_back(int32_t(n));
        }
        for (int32_t n : split) lat.split(n);
    }
    const auto tb = Clock::now();
    lat.build();
    const double tBuild = std::chrono::duration<double>(Clock::now() - tb).count();

    model::TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    model::Attribute attr("density", model::AttributeType::Float, lat, {0.0});
    std::vector<double> cv(attr.lattice().anchorCount());
    std::uniform_real_distribution<double> uni(0, 1);
    for (double& v : cv) v = uni(rng);
    const double tExtract = seconds([&] { attr.setControlValues(cv); });
    m.addAttribute(attr);
    const auto& field = m.attribute(0).field();

    // Dense grid of the same extent.
    openvdb::FloatGrid::Ptr grid = openvdb::FloatGrid::create(0.0f);
    {
        auto acc = grid->getAccessor();
        for (int i = 0; i <= extent; ++i)
            for (int j = 0; j <= extent; ++j)
                for (int k = 0; k <= extent; ++k) acc.setValue(openvdb::Coord(i, j, k), float(uni(rng)));
    }

    std::vector<openvdb::Vec3d> pts(npts);
    for (auto& p : pts)
        p = openvdb::Vec3d(uni(rng) * extent, uni(rng) * extent, uni(rng) * extent);

    if (std::getenv("TSVDB_BENCH_SORTED")) // diagnostic: coherent access instead of random
        std::sort(pts.begin(), pts.end(), [](const openvdb::Vec3d& a, const openvdb::Vec3d& b) {
            const int ax = int(a[2]) / 4, bx = int(b[2]) / 4, ay = int(a[1]) / 4, by = int(b[1]) / 4;
            return ax != bx ? ax < bx : ay != by ? ay < by : a[0] < b[0];
        });
    std::vector<double> tVal, tGrad, tBox, tQuad, tBatch, tBatchGrad;
    std::vector<double> outV(npts), outG(npts * 3);
    for (int rep = 0; rep < reps; ++rep) {
        tVal.push_back(seconds([&] {
            double s = 0;
            model::EvalResult r;
            for (const auto& p : pts) {
                m.evalIndex(0, p, 0, r, false);
                s += r.value[0];
            }
            gSink = s;
        }));
        tGrad.push_back(seconds([&] {
            double s = 0;
            model::EvalResult r;
            for (const auto& p : pts) {
                m.evalIndex(0, p, 1, r, false);
                s += r.value[0] + r.grad[0][0];
            }
            gSink = s;
        }));
        tBatch.push_back(seconds([&] { m.valuesIndex(0, pts.data(), npts, outV.data(), false, false); }));
        tBatchGrad.push_back(seconds([&] {
            m.gradientsIndex(0, pts.data(), npts, outV.data(), outG.data(), false, false);
        }));
        tBox.push_back(seconds([&] {
            auto acc = grid->getConstAccessor();
            openvdb::tools::GridSampler<openvdb::FloatGrid::ConstAccessor, openvdb::tools::BoxSampler> smp(
                acc, grid->transform());
            double s = 0;
            for (const auto& p : pts) s += smp.isSample(p);
            gSink = s;
        }));
        tQuad.push_back(seconds([&] {
            auto acc = grid->getConstAccessor();
            openvdb::tools::GridSampler<openvdb::FloatGrid::ConstAccessor, openvdb::tools::QuadraticSampler> smp(
                acc, grid->transform());
            double s = 0;
            for (const auto& p : pts) s += smp.isSample(p);
            gSink = s;
        }));
    }
    const double v = median(tVal), g = median(tGrad), b = median(tBox), q = median(tQuad);
    const double vb = median(tBatch), gb = median(tBatchGrad);
    const double n = double(npts);
    std::printf("lattice: extent %d^3, %zu anchors, %zu cells, %zu elements (%zu rational), build %.2f s, "
                "extraction %.2f s, %.1f MB coefficients\n",
                extent, m.attribute(0).lattice().anchorCount(), m.attribute(0).lattice().cellCount(),
                field.elementCount(), field.rationalElementCount(), tBuild, tExtract, field.memoryBytes() / 1e6);
    std::printf("random points: %zu, repetitions: %d, one thread, medians\n", npts, reps);
    std::printf("%-34s %10.1f ns/pt %8.2f Mpts/s\n", "tsvdb value", 1e9 * v / n, n / v / 1e6);
    std::printf("%-34s %10.1f ns/pt %8.2f Mpts/s\n", "tsvdb value+gradient", 1e9 * g / n, n / g / 1e6);
    std::printf("%-34s %10.1f ns/pt %8.2f Mpts/s\n", "tsvdb value, batched", 1e9 * vb / n, n / vb / 1e6);
    std::printf("%-34s %10.1f ns/pt %8.2f Mpts/s\n", "tsvdb value+gradient, batched", 1e9 * gb / n, n / gb / 1e6);
    std::printf("%-34s %10.1f ns/pt %8.2f Mpts/s\n", "openvdb BoxSampler (trilinear)", 1e9 * b / n, n / b / 1e6);
    std::printf("%-34s %10.1f ns/pt %8.2f Mpts/s\n", "openvdb QuadraticSampler", 1e9 * q / n, n / q / 1e6);
    std::printf("ratio value/BoxSampler          %.2f per point, %.2f batched (target <= 2)\n", v / b, vb / b);
    std::printf("ratio gradient/BoxSampler       %.2f per point, %.2f batched (target <= 3)\n", g / b, gb / b);
    std::printf("ratio value/QuadraticSampler    %.2f\n", v / q);
    return 0;
}
