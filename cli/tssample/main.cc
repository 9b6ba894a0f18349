// SPDX-License-Identifier: Apache-2.0
/// @file tssample/main.cc
/// @brief tssample: write tsvdb's built-in sample volume, a procedural heterogeneous object
/// (FloatGrid "opacity" + Vec3SGrid "Cd": a block of smoothly varying material holding a
/// sphere and a slab of other materials with sharp interfaces), as a .vdb file.
///
/// Exit codes: 0 success, 1 error, 2 bad usage.

#include <tsvdb/Version.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/sample/ProceduralCloud.h>
#include <tsvdb/sample/ProceduralVolume.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>

#include <iostream>

using namespace tsvdb;

int main(int argc, char** argv)
{
    const std::string prog = "tssample";
    CLI::App app{"tssample: write the built-in procedural colour + opacity sample volume (.vdb), or a procedural cloud",
                 prog};
    std::string out;
    tsvdb::sample::ProceduralVolume pv;
    app.add_option("output", out, "output .vdb file")->required();
    app.add_option("size", pv.size, "edge of the volume in voxels")->capture_default_str()->check(CLI::Range(8, 2048));
    app.add_option("--voxel-size", pv.voxelSize, "world units per voxel")->capture_default_str()->check(CLI::PositiveNumber);
    bool cloud = false;
    app.add_flag("--cloud", cloud,
                 "write a procedural cumulus-like cloud instead (FloatGrid \"density\", fBm detail down to the voxel "
                 "scale)");
    app.set_version_flag("--version", std::string("tssample ") + TSVDB_VERSION_STRING);
    if (const int rc = tool::parse(app, argc, argv, prog); rc >= 0) return rc;
    try {
        openvdb::initialize();
        openvdb::GridPtrVec grids;
        if (cloud) {
            tsvdb::sample::ProceduralCloud pc;
            pc.size = pv.size;
            pc.voxelSize = pv.voxelSize;
            grids.push_back(pc.makeGrid());
        } else {
            grids = pv.makeGrids();
        }
        tsvdb::io::writeVdbGrids(out, openvdb::GridCPtrVec(grids.begin(), grids.end()));
    } catch (const std::exception& e) {
        std::cerr << prog << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
