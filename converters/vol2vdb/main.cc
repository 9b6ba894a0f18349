// SPDX-License-Identifier: Apache-2.0
/// @file vol2vdb/main.cc
/// @brief vol2vdb: bring dense volumes (raw dumps, NRRD, NIfTI-1) into OpenVDB, so vdb2ts can
/// fit them. Readers: lib/tsvdb/io/VolumeFile (small careful readers; zlib for gzip).
///
/// Exit codes: 0 success, 1 error (unreadable or malformed input, unwritable output), 2 bad usage.

#include <tsvdb/Exception.h>
#include <tsvdb/Version.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/io/VolumeFile.h>
#include <tsvdb/util/Parse.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <iostream>
#include <sstream>

using namespace tsvdb;

namespace {

const char* kProg = "vol2vdb";

std::vector<double> parseList(const std::string& s, const char* flag) { return util::parseNumbers(s, flag); }

} // namespace

int main(int argc, char** argv)
{
    std::string input, output, dims, type, endian = "little", spacing, name = "density";
    double threshold = -INFINITY;
    uint64_t offset = 0;
    bool half = false, verbose = false;
    CLI::App app{"vol2vdb: convert a raw, NRRD or NIfTI-1 volume into an OpenVDB FloatGrid", kProg};
    app.add_option("input", input, "input volume (.raw, .nrrd, .nhdr, .nii, .nii.gz)")->required();
    app.add_option("output", output, "output .vdb")->required();
    app.add_option("--dims", dims, "raw: X,Y,Z samples (x fastest)");
    app.add_option("--type", type, "raw: uint8, int8, uint16, int16, uint32, int32, float32 or float64");
    app.add_option("--endian", endian, "raw: little or big")->capture_default_str();
    app.add_option("--spacing", spacing, "raw: voxel spacing X,Y,Z (default 1,1,1)");
    app.add_option("--offset", offset, "raw: header bytes to skip")->capture_default_str();
    app.add_option("--threshold", threshold, "values at or below this become inactive background (default: keep all)");
    app.add_option("--name", name, "grid name")->capture_default_str();
    app.add_flag("--half", half, "store the grid as half floats in the file");
    app.add_flag("-v,--verbose", verbose, "print what was read");
    app.set_version_flag("--version", std::string("vol2vdb ") + TSVDB_VERSION_STRING + " (library " +
                                          libraryVersion() + ", OpenVDB " + openvdb::getLibraryVersionString() + ")");
    app.footer("Exit codes: 0 success, 1 error, 2 bad usage.");
    if (const int rc = tool::parse(app, argc, argv, kProg); rc >= 0) return rc;
    if (const int rc = tool::refuseOverwritingInputs(kProg, {{"input", input}}, {{"output", output}}); rc >= 0)
        return rc;

    io::RawSpec raw;
    const bool isRaw = !dims.empty() || !type.empty();
    try {
        if (isRaw) {
            if (dims.empty() || type.empty()) throw ValueError("a raw volume needs both --dims and --type");
            const std::vector<double> d = parseList(dims, "--dims");
            if (d.size() != 3) throw ValueError("--dims: expected X,Y,Z");
            for (int a = 0; a < 3; ++a) {
                if (!(d[size_t(a)] >= 1 && d[size_t(a)] == std::floor(d[size_t(a)]) && d[size_t(a)] <= double(1 << 24)))
                    throw ValueError("--dims: expected positive integers, got '" + dims + "'");
                raw.dims[size_t(a)] = int64_t(d[size_t(a)]);
            }
            try {
                raw.type = io::sampleTypeFromName(type);
            } catch (const ValueError& e) {
                throw ValueError(std::string("--type: ") + e.what());
            }
            if (endian != "little" && endian != "big") throw ValueError("--endian: expected little or big");
            raw.bigEndian = endian == "big";
            raw.offset = offset;
            if (!spacing.empty()) {
                const std::vector<double> s = parseList(spacing, "--spacing");
                if (s.size() != 3 || !(s[0] > 0 && s[1] > 0 && s[2] > 0)) throw ValueError("--spacing: expected three positive numbers");
                raw.spacing = {s[0], s[1], s[2]};
            }
        } else if (!spacing.empty() || offset) {
            throw ValueError("--spacing and --offset apply to raw volumes (with --dims and --type)");
        }
        if (name.empty()) throw ValueError("--name must not be empty");
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return tool::kUsageError;
    }

    try {
        const auto t0 = std::chrono::steady_clock::now();
        openvdb::initialize();
        const io::DenseVolume v = io::readVolume(input, isRaw ? &raw : nullptr);
        if (!v.dataPath.empty()) // a detached NRRD's data file is an input too
            if (const int rc = tool::refuseOverwritingInputs(kProg, {{"data file", v.dataPath}}, {{"output", output}});
                rc >= 0)
                return rc;
        openvdb::FloatGrid::Ptr g = openvdb::FloatGrid::create(0.0f);
        g->setName(name);
        g->setGridClass(openvdb::GRID_FOG_VOLUME);
        openvdb::math::MapBase::Ptr map(new openvdb::math::AffineMap(v.indexToWorld));
        g->setTransform(openvdb::math::Transform::Ptr(new openvdb::math::Transform(
            openvdb::math::simplify(openvdb::StaticPtrCast<openvdb::math::AffineMap>(map)))));
        {
            auto acc = g->getAccessor();
            uint64_t nonFinite = 0;
            for (int64_t z = 0; z < v.dims[2]; ++z)
                for (int64_t y = 0; y < v.dims[1]; ++y)
                    for (int64_t x = 0; x < v.dims[0]; ++x) {
                        const float val = float(v.at(x, y, z));
                        if (!std::isfinite(val)) {
                            ++nonFinite;
                            continue;
                        }
                        if (double(val) > threshold) acc.setValue(openvdb::Coord(int(x), int(y), int(z)), val);
                    }
            if (nonFinite)
                std::fprintf(stderr, "%s: %s: %llu NaN/Inf samples left inactive\n", kProg, input.c_str(),
                             (unsigned long long)nonFinite);
        }
        g->setSaveFloatAsHalf(half);
        g->insertMeta("source", openvdb::StringMetadata(input));
        io::writeVdbGrids(output, {g});
        if (verbose) {
            const openvdb::Vec3d vs = g->voxelSize();
            std::fprintf(stderr, "%s: %lldx%lldx%lld samples, voxel size %g %g %g, %llu active voxels, %.3f s\n", kProg,
                         (long long)v.dims[0], (long long)v.dims[1], (long long)v.dims[2], vs[0], vs[1], vs[2],
                         (unsigned long long)g->activeVoxelCount(),
                         std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
        }
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
