// SPDX-License-Identifier: Apache-2.0
/// @file tsclassify/main.cc
/// @brief tsclassify: label the features of a volume (a .vdb grid or a .ts model attribute)
/// by seeded region growing with thresholds (METHOD.md 7), into an Int32Grid of labels.
///
/// Exit codes: 0 success, 1 error (unreadable input, unwritable output, ...), 2 bad usage.

#include <tsvdb/Exception.h>
#include <tsvdb/Version.h>
#include <tsvdb/classify/RegionGrowing.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbBake.h>
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/util/Json.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>

#include <iostream>
#include <sstream>

using namespace tsvdb;

namespace {
const char* kProg = "tsclassify";

bool endsWith(const std::string& s, const std::string& e)
{
    return s.size() >= e.size() && s.compare(s.size() - e.size(), e.size(), e) == 0;
}
} // namespace

int main(int argc, char** argv)
{
    std::string input, output, gridName, summaryPath;
    std::vector<std::string> featureSpecs;
    CLI::App app{"tsclassify: seeded region growing by thresholds into a label grid (0 = none, feature k = k)", kProg};
    app.add_option("input", input, "input volume: .vdb (a float grid) or .ts (a scalar attribute)")->required();
    app.add_option("output", output, "output .vdb with an Int32Grid 'labels'")->required();
    app.add_option("--feature", featureSpecs,
                   "NAME:LO:HI:I,J,K[;I,J,K...]: grow from the seeds (voxel index coordinates) through 6-connected "
                   "voxels with values in [LO, HI]; repeat for more features (label = order)")
        ->required();
    app.add_option("--grid", gridName, "grid (or attribute) to classify (default: the first float one)");
    app.add_option("--summary", summaryPath, "also write the JSON summary to this file");
    app.set_version_flag("--version", std::string("tsclassify ") + TSVDB_VERSION_STRING + " (library " +
                                          libraryVersion() + ", OpenVDB " + openvdb::getLibraryVersionString() + ")");
    app.footer("Exit codes: 0 success, 1 error, 2 bad usage. The JSON summary goes to stdout.");
    if (const int rc = tool::parse(app, argc, argv, kProg); rc >= 0) return rc;
    if (const int rc = tool::refuseOverwritingInputs(kProg, {{"input", input}},
                                                     {{"output", output}, {"--summary", summaryPath}});
        rc >= 0)
        return rc;
    std::vector<classify::Feature> features;
    try {
        for (const std::string& s : featureSpecs) features.push_back(classify::parseFeature(s));
    } catch (const std::exception& e) {
        std::cerr << kProg << ": --feature: " << e.what() << "\n";
        return tool::kUsageError;
    }

    try {
        openvdb::initialize();
        openvdb::FloatGrid::Ptr grid;
        if (endsWith(input, ".ts")) {
            const model::TSplineVolume m = io::readModel(input);
            size_t attr = m.attributeCount();
            if (!gridName.empty()) attr = m.attributeIndex(gridName);
            else
                for (size_t i = 0; i < m.attributeCount() && attr == m.attributeCount(); ++i)
                    if (m.attribute(i).type() == model::AttributeType::Float) attr = i;
            if (attr == m.attributeCount()) throw ValueError(input + ": no scalar attribute to classify");
            if (m.attribute(attr).type() != model::AttributeType::Float)
                throw ValueError(input + ": attribute '" + m.attribute(attr).name() + "' is not scalar");
            io::BakeOptions bo;
            bo.backgroundTolerance = 0.0; // every voxel of the active blocks
            grid = openvdb::GridBase::grid<openvdb::FloatGrid>(io::bakeAttribute(m, attr, bo).front());
            if (!grid) throw ValueError(input + ": attribute '" + m.attribute(attr).name() + "' is stored in double precision; not supported here");
        } else {
            const openvdb::GridPtrVec grids = io::readVdbGrids(input);
            openvdb::GridBase::Ptr g;
            if (!gridName.empty()) g = io::findGrid(grids, gridName, input);
            else
                for (const auto& x : grids)
                    if (!g && openvdb::GridBase::grid<openvdb::FloatGrid>(x)) g = x;
            grid = openvdb::GridBase::grid<openvdb::FloatGrid>(g);
            if (!grid) throw ValueError(input + ": " + (gridName.empty() ? std::string("no float grid") : "grid '" + gridName + "' is not a float grid"));
        }
        const classify::Classification c = classify::classify(*grid, features);
        for (size_t k = 0; k < features.size(); ++k)
            for (const auto& s : c.features[k].rejectedSeeds)
                std::cerr << kProg << ": warning: feature '" << features[k].name << "': seed " << s
                          << " is outside the grid or its value is outside [" << features[k].lo << ", " << features[k].hi
                          << "]\n";
        io::writeVdbGrids(output, {c.labels});
        std::ostringstream j;
        j << "{\n  \"input\": \"" << util::jsonEscape(input) << "\",\n  \"grid\": \"" << util::jsonEscape(grid->getName())
          << "\",\n  \"overlap_voxels\": " << c.overlapVoxels << ",\n  \"labels\": [\n";
        for (size_t k = 0; k < features.size(); ++k) {
            j << "    {\"label\": " << k + 1 << ", \"name\": \"" << util::jsonEscape(features[k].name)
              << "\", \"lo\": " << features[k].lo << ", \"hi\": " << features[k].hi << ", \"seeds\": " << features[k].seeds.size()
              << ", \"rejected_seeds\": " << c.features[k].rejectedSeeds.size() << ", \"grown\": " << c.features[k].grown
              << ", \"voxels\": " << c.features[k].labelled << "}" << (k + 1 < features.size() ? "," : "") << "\n";
        }
        j << "  ]\n}\n";
        std::cout << j.str();
        if (!summaryPath.empty()) io::writeFileAtomic(summaryPath, j.str().data(), j.str().size());
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
