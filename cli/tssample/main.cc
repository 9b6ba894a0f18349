// SPDX-License-Identifier: Apache-2.0
/// @file tssample/main.cc
/// @brief tssample: build a quick T-spline model of a VDB FloatGrid by quasi-interpolation
/// (each control value is the grid's trilinear value at its anchor's Greville point), on a
/// lattice refined once where the grid varies. It is the demo's and the tests' way to get a
/// real model from real data; it does NOT fit. Least-squares fitting with error control is
/// vdb2ts.
///
/// Exit codes: 0 success, 1 error, 2 bad usage.

#include <tsvdb/Exception.h>
#include <tsvdb/Version.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbIo.h>

#include <CLI/CLI.hpp>
#include <openvdb/tools/Interpolation.h>

#include <algorithm>
#include <iostream>

using namespace tsvdb;

int main(int argc, char** argv)
{
    const std::string prog = "tssample";
    CLI::App app{"tssample: quasi-interpolating T-spline model of a VDB FloatGrid (demo; use "
                 "vdb2ts for a least-squares fit)",
                 prog};
    std::string in, out, gridName;
    int cell = 8, levels = 1;
    double detail = 0.05;
    app.add_option("input", in, "input .vdb file")->required();
    app.add_option("output", out, "output .ts model")->required();
    app.add_option("--grid", gridName, "FloatGrid to use (default: the first FloatGrid)");
    app.add_option("--cell", cell, "initial cell size in voxels (power of two)")->capture_default_str();
    app.add_option("--levels", levels, "refinement levels where the grid varies")->capture_default_str();
    app.add_option("--detail", detail, "split a cell when its sampled values vary by more than this "
                                       "fraction of the range")->capture_default_str();
    app.set_version_flag("--version", std::string("tssample ") + TSVDB_VERSION_STRING);
    try {
        app.parse(argc, argv);
    } catch (const CLI::ParseError& e) {
        if (e.get_exit_code() != 0) {
            std::cerr << prog << ": " << e.what() << " (see --help)\n";
            return 2;
        }
        return app.exit(e);
    }
    if (cell < 1 || (cell & (cell - 1)) != 0) {
        std::cerr << prog << ": --cell " << cell << " is not a power of two\n";
        return 2;
    }

    try {
        const openvdb::GridPtrVec grids = io::readVdbGrids(in);
        openvdb::FloatGrid::Ptr grid;
        if (gridName.empty()) {
            for (const auto& g : grids)
                if ((grid = openvdb::GridBase::grid<openvdb::FloatGrid>(g))) break;
            if (!grid) throw LookupError(in + ": no FloatGrid in the file");
        } else {
            grid = openvdb::GridBase::grid<openvdb::FloatGrid>(io::findGrid(grids, gridName, in));
            if (!grid) throw ValueError(in + ": grid '" + gridName + "' is not a FloatGrid");
        }
        const openvdb::CoordBBox bbox = grid->evalActiveVoxelBoundingBox();
        if (bbox.empty()) throw ValueError(in + ": grid '" + grid->getName() + "' has no active voxels");
        float vmin, vmax;
        grid->evalMinMax(vmin, vmax);
        const double range = std::max(1e-30, double(vmax) - vmin);

        int32_t rootSize = cell;
        lattice::Coord origin, counts;
        model::domainFor(bbox, rootSize, origin, counts);
        model::TSplineVolume m(origin, rootSize, counts);
        m.setTransform(grid->transform());
        m.activeBlocks().setFromTopology(grid->tree());
        m.setActiveVoxelCount(grid->activeVoxelCount());

        const openvdb::tools::GridSampler<openvdb::FloatGrid, openvdb::tools::BoxSampler> sampler(*grid);
        lattice::TLattice lat = m.makeLattice();
        for (int l = 0; l < levels; ++l) {
            lat.build();
            std::vector<int32_t> toSplit;
            for (size_t c = 0; c < lat.cellCount(); ++c) {
                const auto b = lat.cellBox(c);
                if (b.extent()[0] < 2) continue;
                double lo = 1e300, hi = -1e300;
                for (int k = 0; k < 27; ++k) {
                    const openvdb::Vec3d p(b.lo[0] + 0.5 * (k % 3) * b.extent()[0],
                                           b.lo[1] + 0.5 * ((k / 3) % 3) * b.extent()[1],
                                           b.lo[2] + 0.5 * (k / 9) * b.extent()[2]);
                    const double v = sampler.isSample(p);
                    lo = std::min(lo, v);
                    hi = std::max(hi, v);
                }
                if (hi - lo > detail * range) toSplit.push_back(lat.cellNode(c));
            }
            for (int32_t n : toSplit) lat.split(n);
        }
        model::Attribute attr(grid->getName().empty() ? "density" : grid->getName(), model::AttributeType::Float,
                              std::move(lat), {double(grid->background())});
        std::vector<double> values(attr.lattice().anchorCount());
        for (size_t a = 0; a < values.size(); ++a) values[a] = sampler.isSample(attr.lattice().greville(a));
        attr.setControlValues(std::move(values));
        m.addAttribute(std::move(attr));
        std::string cmd;
        for (int i = 0; i < argc; ++i) cmd += (i ? " " : "") + std::string(argv[i]);
        m.setMeta("command", cmd);
        m.setMeta("method", "quasi-interpolation at Greville points (tssample)");
        m.setMeta("source", in);
        io::writeModel(m, out);
    } catch (const std::exception& e) {
        std::cerr << prog << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
