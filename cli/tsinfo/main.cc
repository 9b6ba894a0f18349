// SPDX-License-Identifier: Apache-2.0
/// @file tsinfo/main.cc
/// @brief tsinfo: print what a .ts model holds (domain, transform, attributes, fit statistics,
/// active blocks, size and bits per active voxel), as text or JSON.
///
/// Exit codes: 0 success, 1 the model could not be read, 2 bad usage.

#include <tsvdb/Version.h>
#include <tsvdb/io/ModelInfo.h>
#include <tsvdb/io/TsFile.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>

#include <cstdio>
#include <iomanip>
#include <iostream>
#include <sstream>

using namespace tsvdb;

int main(int argc, char** argv)
{
    const std::string prog = "tsinfo";
    CLI::App app{"tsinfo: describe a tsvdb T-spline model (.ts)", prog};
    std::string path;
    bool json = false, elements = false;
    app.add_option("model", path, "model file (.ts)")->required();
    app.add_flag("--json", json, "print JSON instead of text");
    app.add_flag("--elements", elements,
                 "also count the Bezier elements and the rational ones (extracts every cell: seconds and "
                 "gigabytes for millions of control points)");
    app.set_version_flag("--version", std::string("tsinfo ") + TSVDB_VERSION_STRING + " (library " +
                                          libraryVersion() + ", OpenVDB " + openvdb::getLibraryVersionString() + ")");
    if (const int rc = tool::parse(app, argc, argv, prog); rc >= 0) return rc;

    try {
        openvdb::initialize();
        const std::vector<uint8_t> bytes = io::readFileBytes(path);
        const uint32_t version = io::formatVersion(bytes.data(), bytes.size(), path);
        io::FileLayout layout;
        io::ReadOptions ro;
        ro.layout = &layout;
        // Without --elements nothing is extracted: the summary needs the lattice, not the
        // Bezier form (which takes gigabytes for millions of control points).
        ro.extraction = elements ? model::Extraction::Eager : model::Extraction::Lazy;
        const model::TSplineVolume m = io::deserializeModel(bytes.data(), bytes.size(), path, ro);

        io::ModelFileInfo file;
        file.path = path;
        file.formatVersion = version;
        file.bytes = bytes.size();
        file.layout = layout;
        const std::vector<io::AttributeSummary> attrs = io::summarize(m, &file);
        size_t totalCp = 0;
        for (const auto& s : attrs) totalCp += s.controlPoints;
        const auto dom = m.domain();
        const openvdb::BBoxd world = io::worldDomain(m);
        const auto vs = m.transform()->voxelSize();
        const double bpav = m.activeVoxelCount() ? 8.0 * double(bytes.size()) / double(m.activeVoxelCount()) : 0.0;
        auto bitsPerVoxel = [&](uint64_t b) {
            return m.activeVoxelCount() ? 8.0 * double(b) / double(m.activeVoxelCount()) : 0.0;
        };
        const auto& M = m.indexToWorld();
        auto num = [](double v) {
            std::ostringstream o;
            o << std::setprecision(10) << v;
            return o.str();
        };

        std::ostringstream o;
        if (json) {
            o << io::modelInfoJson(m, &file);
        } else {
            o << path << "\n";
            o << "  format version   " << version << "\n";
            o << "  file size        " << bytes.size() << " bytes\n";
            o << "  domain (index)   [" << dom.lo[0] << ", " << dom.lo[1] << ", " << dom.lo[2] << "] - [" << dom.hi[0]
              << ", " << dom.hi[1] << ", " << dom.hi[2] << "], root cells " << m.rootSize() << "^3 x "
              << m.rootCounts()[0] << "x" << m.rootCounts()[1] << "x" << m.rootCounts()[2] << "\n";
            o << "  domain (world)   " << world.min() << " - " << world.max() << "\n";
            o << "  voxel size       " << vs << "\n";
            o << "  index to world   ";
            for (int i = 0; i < 4; ++i) {
                o << (i ? " " : "") << "[";
                for (int j = 0; j < 4; ++j) o << (j ? " " : "") << num(M(i, j));
                o << "]";
            }
            o << "\n";
            o << "  active blocks    " << m.activeBlocks().count() << " of " << m.activeBlocks().blockSize() << "^3 voxels\n";
            o << "  active voxels    " << m.activeVoxelCount() << " (source)\n";
            if (m.activeBlocks().hasVoxelMask())
                o << "  voxel mask       " << m.activeBlocks().partialBlockCount() << " partial blocks, "
                  << m.activeBlocks().activeVoxelCount() << " voxels (the background elsewhere)\n";
            else
                o << "  voxel mask       none (every voxel of an active block)\n";
            if (m.activeBlocks().materialCount() > 0)
                o << "  materials        " << m.activeBlocks().materialCount() << ", a part of each attribute per material; "
                  << m.activeBlocks().mixedBlockCount() << " blocks of several materials\n";
            o << "  bits/active vox  " << std::fixed << std::setprecision(3) << bpav << std::defaultfloat << "\n";
            o << "  control points   " << totalCp << " in " << attrs.size() << " attribute(s)\n";
            for (size_t i = 0; i < attrs.size(); ++i) {
                const auto& s = attrs[i];
                const model::FitStats st = m.fitStats(i);
                o << "  attribute '" << s.name << "' (" << s.type << ")\n";
                o << "    control points " << s.controlPoints << ", cells " << s.cells;
                if (s.elementsKnown) o << ", elements " << s.elements << " (" << s.rationalElements << " rational)";
                o << "\n";
                o << "    refinement     depth " << s.depth << ", smallest cell " << s.minCell << " voxels\n";
                o << "    coding         " << s.coding;
                if (s.quantisationStep > 0.0) {
                    const bool several = s.quantisationStepMax > s.quantisationStep; // materials' own steps
                    o << (several ? ", steps " : ", step ") << std::setprecision(4) << s.quantisationStep;
                    if (several) o << "-" << s.quantisationStepMax;
                    if (st.valid && st.valueMax > st.valueMin) {
                        o << " (" << 100 * s.quantisationStep / (st.valueMax - st.valueMin);
                        if (several) o << "-" << 100 * s.quantisationStepMax / (st.valueMax - st.valueMin);
                        o << "% of the range)";
                    }
                    o << std::setprecision(6);
                }
                o << "\n    bytes          " << s.bytes << " (structure " << s.structureBytes << ", values "
                  << s.valueBytes << "): " << std::fixed << std::setprecision(3) << bitsPerVoxel(s.bytes)
                  << " bits per active voxel, "
                  << (s.controlPoints ? 8.0 * double(s.valueBytes) / double(s.controlPoints) : 0.0)
                  << " bits per control point" << std::defaultfloat << std::setprecision(6) << "\n";
                if (st.valid) {
                    o << std::setprecision(4);
                    o << "    fit            " << st.sampleCount << " samples, range [" << st.valueMin << ", "
                      << st.valueMax << "], max error " << 100 * st.maxError << "%, mean " << 100 * st.meanError
                      << "%, RMSE " << st.rmse << "\n";
                    o << "                   tolerance " << 100 * st.tolerance << "% "
                      << (st.toleranceReached ? "reached" : "NOT reached") << ", smoothing " << st.smoothing
                      << ", " << st.iterations.size() << " iterations, " << st.seconds << " s\n";
                    o << std::setprecision(6);
                } else {
                    o << "    fit            (no fit statistics stored)\n";
                }
            }
            o << "  sections        ";
            for (const auto& sec : layout.sections) o << " " << sec.tag << " " << sec.bytes;
            o << " (bytes)\n";
            for (const auto& kv : m.metadata()) o << "  meta " << kv.first << " = " << kv.second << "\n";
        }
        std::cout << o.str();
    } catch (const std::exception& e) {
        std::cerr << prog << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
