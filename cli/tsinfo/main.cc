// SPDX-License-Identifier: Apache-2.0
/// @file tsinfo/main.cc
/// @brief tsinfo: print what a .ts model holds (domain, transform, attributes, fit statistics,
/// active blocks, size and bits per active voxel), as text or JSON.
///
/// Exit codes: 0 success, 1 the model could not be read, 2 bad usage.

#include <tsvdb/Version.h>
#include <tsvdb/util/Json.h>
#include <tsvdb/io/TsFile.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>

#include <cstdio>
#include <iomanip>
#include <iostream>
#include <sstream>

using namespace tsvdb;
using util::jsonEscape;

namespace {

struct AttrSummary {
    std::string name, type;
    size_t controlPoints = 0, cells = 0, elements = 0, rationalElements = 0;
    int depth = 0, minCell = 0;
    io::FileLayout::Attribute layout;
    uint64_t bytes = 0; ///< its ATTR and BERR sections
};

std::string num(double v)
{
    std::ostringstream o;
    o << std::setprecision(10) << v;
    return o.str();
}

} // namespace

int main(int argc, char** argv)
{
    const std::string prog = "tsinfo";
    CLI::App app{"tsinfo: describe a tsvdb T-spline model (.ts)", prog};
    std::string path;
    bool json = false;
    app.add_option("model", path, "model file (.ts)")->required();
    app.add_flag("--json", json, "print JSON instead of text");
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
        const model::TSplineVolume m = io::deserializeModel(bytes.data(), bytes.size(), path, ro);

        const auto dom = m.domain();
        openvdb::BBoxd world;
        for (int c = 0; c < 8; ++c) {
            const openvdb::Vec3d p((c & 1) ? dom.hi[0] : dom.lo[0], (c & 2) ? dom.hi[1] : dom.lo[1],
                                   (c & 4) ? dom.hi[2] : dom.lo[2]);
            const openvdb::Vec3d w = m.indexToWorld(p);
            if (c == 0) world = openvdb::BBoxd(w, w);
            else world.expand(w);
        }
        const auto vs = m.transform()->voxelSize();
        const double bpav = m.activeVoxelCount() ? 8.0 * double(bytes.size()) / double(m.activeVoxelCount()) : 0.0;
        std::vector<AttrSummary> attrs;
        size_t totalCp = 0;
        for (size_t i = 0; i < m.attributeCount(); ++i) {
            const auto& a = m.attribute(i);
            AttrSummary s;
            s.name = a.name();
            s.type = model::typeName(a.type());
            s.controlPoints = a.lattice().anchorCount();
            s.cells = a.lattice().cellCount();
            s.elements = a.lattice().elementCount();
            s.rationalElements = a.field().rationalElementCount();
            s.depth = a.lattice().maxDepth();
            s.minCell = a.lattice().rootSize() >> s.depth;
            if (i < layout.attributes.size()) s.layout = layout.attributes[i];
            totalCp += s.controlPoints;
            attrs.push_back(s);
        }
        for (const auto& sec : layout.sections)
            if (sec.attribute >= 0 && size_t(sec.attribute) < attrs.size()) attrs[size_t(sec.attribute)].bytes += sec.bytes;
        auto bitsPerVoxel = [&](uint64_t b) {
            return m.activeVoxelCount() ? 8.0 * double(b) / double(m.activeVoxelCount()) : 0.0;
        };
        const auto& M = m.indexToWorld();

        std::ostringstream o;
        if (json) {
            o << "{\n  \"file\": \"" << jsonEscape(path) << "\",\n  \"format_version\": " << version
              << ",\n  \"file_bytes\": " << bytes.size() << ",\n  \"domain_index\": {\"min\": [" << dom.lo[0]
              << ", " << dom.lo[1] << ", " << dom.lo[2] << "], \"max\": [" << dom.hi[0] << ", " << dom.hi[1]
              << ", " << dom.hi[2] << "]},\n  \"domain_world\": {\"min\": [" << num(world.min()[0]) << ", "
              << num(world.min()[1]) << ", " << num(world.min()[2]) << "], \"max\": [" << num(world.max()[0])
              << ", " << num(world.max()[1]) << ", " << num(world.max()[2]) << "]},\n  \"root_size\": "
              << m.rootSize() << ",\n  \"index_to_world\": [";
            for (int i = 0; i < 4; ++i) {
                o << (i ? ", " : "") << "[";
                for (int j = 0; j < 4; ++j) o << (j ? ", " : "") << num(M(i, j));
                o << "]";
            }
            o << "],\n  \"voxel_size\": [" << num(vs[0]) << ", " << num(vs[1]) << ", " << num(vs[2])
              << "],\n  \"active_blocks\": " << m.activeBlocks().count() << ",\n  \"block_size\": "
              << m.activeBlocks().blockSize() << ",\n  \"active_voxels\": " << m.activeVoxelCount()
              << ",\n  \"bits_per_active_voxel\": " << num(bpav) << ",\n  \"control_points\": " << totalCp
              << ",\n  \"attributes\": [";
            for (size_t i = 0; i < attrs.size(); ++i) {
                const auto& s = attrs[i];
                const auto& st = m.attribute(i).fitStats();
                o << (i ? "," : "") << "\n    {\"name\": \"" << jsonEscape(s.name) << "\", \"type\": \"" << s.type
                  << "\", \"control_points\": " << s.controlPoints << ", \"cells\": " << s.cells
                  << ", \"elements\": " << s.elements << ", \"rational_elements\": " << s.rationalElements
                  << ", \"depth\": " << s.depth << ", \"min_cell\": " << s.minCell << ", \"coding\": \""
                  << s.layout.coding << "\", \"quantisation_step\": " << num(s.layout.quantisationStep)
                  << ", \"quantisation_step_pct\": "
                  << num(st.valid && st.valueMax > st.valueMin
                             ? 100 * s.layout.quantisationStep / (st.valueMax - st.valueMin)
                             : 0.0)
                  << ", \"bytes\": " << s.bytes << ", \"structure_bytes\": " << s.layout.structureBytes
                  << ", \"value_bytes\": " << s.layout.valueBytes << ", \"bits_per_active_voxel\": "
                  << num(bitsPerVoxel(s.bytes)) << ", \"bits_per_control_point\": "
                  << num(s.controlPoints ? 8.0 * double(s.layout.valueBytes) / double(s.controlPoints) : 0.0)
                  << ", \"background\": [";
                for (size_t c = 0; c < m.attribute(i).background().size(); ++c)
                    o << (c ? ", " : "") << num(m.attribute(i).background()[c]);
                o << "]";
                if (st.valid) {
                    o << ", \"fit\": {\"samples\": " << st.sampleCount << ", \"value_min\": " << num(st.valueMin)
                      << ", \"value_max\": " << num(st.valueMax) << ", \"max_error_pct\": " << num(100 * st.maxError)
                      << ", \"mean_error_pct\": " << num(100 * st.meanError) << ", \"rmse\": " << num(st.rmse)
                      << ", \"tolerance_pct\": " << num(100 * st.tolerance) << ", \"tolerance_reached\": "
                      << (st.toleranceReached ? "true" : "false") << ", \"smoothing\": " << num(st.smoothing)
                      << ", \"seconds\": " << num(st.seconds) << ", \"iterations\": [";
                    for (size_t k = 0; k < st.iterations.size(); ++k) {
                        const auto& it = st.iterations[k];
                        o << (k ? ", " : "") << "{\"control_points\": " << it.controlPoints
                          << ", \"max_error_pct\": " << num(100 * it.maxError) << ", \"mean_error_pct\": "
                          << num(100 * it.meanError) << ", \"seconds\": " << num(it.seconds) << "}";
                    }
                    o << "]}";
                }
                o << "}";
            }
            o << "\n  ],\n  \"sections\": [";
            for (size_t i = 0; i < layout.sections.size(); ++i)
                o << (i ? ", " : "") << "{\"tag\": \"" << jsonEscape(layout.sections[i].tag) << "\", \"bytes\": "
                  << layout.sections[i].bytes << "}";
            o << "],\n  \"metadata\": {";
            for (size_t i = 0; i < m.metadata().size(); ++i)
                o << (i ? ", " : "") << "\"" << jsonEscape(m.metadata()[i].first) << "\": \""
                  << jsonEscape(m.metadata()[i].second) << "\"";
            o << "}\n}\n";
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
            o << "  bits/active vox  " << std::fixed << std::setprecision(3) << bpav << std::defaultfloat << "\n";
            o << "  control points   " << totalCp << " in " << attrs.size() << " attribute(s)\n";
            for (size_t i = 0; i < attrs.size(); ++i) {
                const auto& s = attrs[i];
                const auto& st = m.attribute(i).fitStats();
                o << "  attribute '" << s.name << "' (" << s.type << ")\n";
                o << "    control points " << s.controlPoints << ", cells " << s.cells << ", elements "
                  << s.elements << " (" << s.rationalElements << " rational)\n";
                o << "    refinement     depth " << s.depth << ", smallest cell " << s.minCell << " voxels\n";
                o << "    coding         " << s.layout.coding;
                if (s.layout.quantisationStep > 0.0) {
                    o << ", step " << std::setprecision(4) << s.layout.quantisationStep;
                    if (st.valid && st.valueMax > st.valueMin)
                        o << " (" << 100 * s.layout.quantisationStep / (st.valueMax - st.valueMin) << "% of the range)";
                    o << std::setprecision(6);
                }
                o << "\n    bytes          " << s.bytes << " (structure " << s.layout.structureBytes << ", values "
                  << s.layout.valueBytes << "): " << std::fixed << std::setprecision(3) << bitsPerVoxel(s.bytes)
                  << " bits per active voxel, "
                  << (s.controlPoints ? 8.0 * double(s.layout.valueBytes) / double(s.controlPoints) : 0.0)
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
