// SPDX-License-Identifier: Apache-2.0
/// @file ts2vdb/main.cc
/// @brief ts2vdb: bake the attributes of a .ts model back into OpenVDB grids, at the source
/// resolution, at any other (the model is continuous), or at a reference grid's voxels; and
/// measure a model against its source.
///
/// Exit codes: 0 success, 1 error (unreadable input, unwritable output, ...), 2 bad usage.

#include <tsvdb/Exception.h>
#include <tsvdb/Version.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbBake.h>
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/fit/SampleSource.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>
#include <tbb/global_control.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <iostream>
#include <memory>

using namespace tsvdb;
using Clock = std::chrono::steady_clock;

namespace {

const char* kProg = "ts2vdb";

struct Options {
    std::string input, output, like, errorAgainst;
    std::vector<std::string> attributes;
    double scale = 0.0, voxelSize = 0.0, backgroundTolerance = 1e-3;
    bool gradient = false, verbose = false;
    int threads = 0;
};

/// |model - source| (max over channels) at the source's samples, as vdb2ts defines them (active
/// voxels and tiles, and inactive voxels of active leaves with their stored value): max and
/// mean as fractions of the samples' value range, PSNR, and a per-voxel error grid.
struct ErrorReport {
    double maxError = 0, meanError = 0, psnr = 0, range = 0;
    uint64_t voxels = 0;
};

ErrorReport compare(const model::TSplineVolume& m, size_t attr, const openvdb::GridBase::ConstPtr& src,
                    openvdb::FloatGrid& err)
{
    const std::unique_ptr<fit::SampleSource> samples = fit::makeGridSource(src);
    const int ch = samples->channels();
    if (ch != m.attribute(attr).channels())
        throw ValueError("grid '" + src->getName() + "' (" + src->valueType() + ") does not match attribute '" +
                         m.attribute(attr).name() + "' (" + model::typeName(m.attribute(attr).type()) + ")");
    std::vector<openvdb::Coord> ijk;
    std::vector<openvdb::Vec3d> pos;
    std::vector<double> q;
    auto cur = samples->cursor();
    double v[3];
    const openvdb::math::Transform& xf = src->transform();
    for (const openvdb::CoordBBox& box : samples->regions())
        for (auto it = box.begin(); it; ++it)
            if (cur->at(*it, v)) {
                ijk.push_back(*it);
                pos.push_back(m.worldToIndex(xf.indexToWorld(*it)));
                q.insert(q.end(), v, v + ch);
            }
    std::vector<double> val(pos.size() * size_t(ch));
    m.valuesIndex(attr, pos.data(), pos.size(), val.data(), /*masked=*/true, /*threaded=*/true);
    ErrorReport r;
    double lo = INFINITY, hi = -INFINITY, sum = 0, sq = 0, mx = 0;
    for (double x : q) {
        lo = std::min(lo, x);
        hi = std::max(hi, x);
    }
    r.range = hi > lo ? hi - lo : 1.0;
    auto eacc = err.getAccessor();
    for (size_t i = 0; i < pos.size(); ++i) {
        double e = 0;
        for (int c = 0; c < ch; ++c) {
            const double d = val[i * size_t(ch) + size_t(c)] - q[i * size_t(ch) + size_t(c)];
            e = std::max(e, std::abs(d));
            sq += d * d;
        }
        sum += e;
        mx = std::max(mx, e);
        eacc.setValue(ijk[i], float(e));
    }
    r.voxels = pos.size();
    r.maxError = mx / r.range;
    r.meanError = r.voxels ? sum / double(r.voxels) / r.range : 0.0;
    const double rmse = r.voxels ? std::sqrt(sq / double(r.voxels * uint64_t(ch))) : 0.0;
    r.psnr = rmse > 0 ? 20.0 * std::log10(r.range / rmse) : INFINITY;
    return r;
}

} // namespace

int main(int argc, char** argv)
{
    Options o;
    CLI::App app{"ts2vdb: bake the attributes of a tsvdb model (.ts) into OpenVDB grids", kProg};
    app.add_option("model", o.input, "input model (.ts)")->required();
    app.add_option("output", o.output, "output .vdb")->required();
    app.add_option("--attributes", o.attributes, "attributes to bake (default: all)")->delimiter(',');
    auto* like = app.add_option("--like", o.like, "sample exactly at the active voxels of the same-named grid of this .vdb");
    auto* scale = app.add_option("--scale", o.scale, "output voxels per model voxel per axis (2: twice the resolution)");
    auto* vs = app.add_option("--voxel-size", o.voxelSize, "output voxel size in world units");
    like->excludes(scale)->excludes(vs);
    scale->excludes(vs);
    app.add_option("--background-tolerance", o.backgroundTolerance,
                   "voxels within this fraction of the value range of the background stay inactive (0: keep all)")
        ->capture_default_str();
    app.add_flag("--gradient", o.gradient, "also write NAME_gradient: the analytic world-space gradient (scalars)");
    app.add_option("--error-against", o.errorAgainst,
                   "write NAME_error = |model - source| at the source's samples (as vdb2ts: active voxels and tiles, inactive voxels of active leaves); print max/mean error and PSNR");
    app.add_option("--threads", o.threads, "worker threads (0 = all cores)")->capture_default_str();
    app.add_flag("-v,--verbose", o.verbose, "print timings");
    app.set_version_flag("--version", std::string("ts2vdb ") + TSVDB_VERSION_STRING + " (library " +
                                          libraryVersion() + ", OpenVDB " + openvdb::getLibraryVersionString() + ")");
    app.footer("Exit codes: 0 success, 1 error, 2 bad usage.");
    if (const int rc = tool::parse(app, argc, argv, kProg); rc >= 0) return rc;
    if (const int rc = tool::refuseOverwritingInputs(
            kProg, {{"model", o.input}, {"--like", o.like}, {"--error-against", o.errorAgainst}},
            {{"output", o.output}});
        rc >= 0)
        return rc;
    if ((app.count("--scale") && !(o.scale > 0.0 && o.scale <= 64.0)) ||
        (app.count("--voxel-size") && !(o.voxelSize > 0.0 && std::isfinite(o.voxelSize))) ||
        !(o.backgroundTolerance >= 0.0) || o.threads < 0) {
        std::cerr << kProg << ": expected --scale in (0, 64], --voxel-size > 0, --background-tolerance >= 0 and "
                  << "--threads >= 0\n";
        return tool::kUsageError;
    }

    try {
        const auto t0 = Clock::now();
        const auto threads = tool::limitThreads(o.threads);
        openvdb::initialize();
        const model::TSplineVolume m = io::readModel(o.input);
        std::vector<size_t> which;
        if (o.attributes.empty())
            for (size_t i = 0; i < m.attributeCount(); ++i) which.push_back(i);
        else
            for (const auto& name : o.attributes) which.push_back(m.attributeIndex(name));

        io::BakeOptions bo;
        bo.gradient = o.gradient;
        bo.backgroundTolerance = o.backgroundTolerance;
        if (app.count("--scale")) bo.scale = o.scale;
        if (app.count("--voxel-size")) {
            const openvdb::Vec3d v = m.transform()->voxelSize();
            if (std::abs(v[0] - v[1]) > 1e-9 * v[0] || std::abs(v[0] - v[2]) > 1e-9 * v[0])
                throw ValueError(o.input + ": the model's voxels are not cubic; use --scale");
            bo.scale = v[0] / o.voxelSize;
            if (!(bo.scale <= 64.0)) throw ValueError("--voxel-size " + std::to_string(o.voxelSize) + " is more than 64x finer than the model's");
        }
        openvdb::GridPtrVec likeGrids, sourceGrids;
        if (!o.like.empty()) likeGrids = io::readVdbGrids(o.like);
        if (!o.errorAgainst.empty()) sourceGrids = io::readVdbGrids(o.errorAgainst);

        openvdb::GridPtrVec out;
        for (size_t ai : which) {
            const model::Attribute& a = m.attribute(ai);
            if (!o.like.empty()) bo.like = io::findGrid(likeGrids, a.name(), o.like);
            openvdb::GridPtrVec g = io::bakeAttribute(m, ai, bo);
            if (!sourceGrids.empty()) {
                openvdb::GridBase::Ptr src = io::findGrid(sourceGrids, a.name(), o.errorAgainst);
                auto err = openvdb::FloatGrid::create(0.0f);
                err->setName(a.name() + "_error");
                err->setTransform(src->transform().copy());
                err->setGridClass(openvdb::GRID_FOG_VOLUME);
                const ErrorReport r = compare(m, ai, src, *err);
                if (r.voxels == 0) throw ValueError(o.errorAgainst + ": grid '" + a.name() + "' has no samples");
                std::printf("%s: %llu samples, max error %.4f%%, mean error %.5f%% of range %g, PSNR %.2f dB\n",
                            a.name().c_str(), (unsigned long long)r.voxels, 100 * r.maxError, 100 * r.meanError, r.range,
                            r.psnr);
                g.push_back(err);
            }
            out.insert(out.end(), g.begin(), g.end());
        }
        std::string cmd;
        for (int i = 0; i < argc; ++i) cmd += (i ? " " : "") + std::string(argv[i]);
        io::writeVdbGrids(o.output, openvdb::GridCPtrVec(out.begin(), out.end()), cmd);
        if (o.verbose)
            std::fprintf(stderr, "%s: %zu grid(s) in %.3f s\n", kProg, out.size(),
                         std::chrono::duration<double>(Clock::now() - t0).count());
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
