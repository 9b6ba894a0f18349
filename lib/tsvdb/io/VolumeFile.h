// SPDX-License-Identifier: Apache-2.0
/// @file VolumeFile.h
/// @brief Readers for the dense volumes users have (raw dumps, NRRD, NIfTI-1), so that vol2vdb
/// can bring them into VDB. Every size in a header is checked against the data that exists
/// before anything is allocated: a header that claims more data than the file holds, or
/// absurd dimensions, raise FormatError naming the file.
#pragma once

#include <openvdb/math/Mat4.h>

#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace tsvdb {
namespace io {

enum class SampleType { UInt8, Int8, UInt16, Int16, UInt32, Int32, Float32, Float64 };
/// "uint8", "int16", "float32", ... @throw ValueError for an unknown name.
SampleType sampleTypeFromName(const std::string& name);
size_t sampleBytes(SampleType t);

/// A dense scalar volume, x fastest, values already scaled (NIfTI slope / intercept).
struct DenseVolume {
    std::array<int64_t, 3> dims{{0, 0, 0}};
    std::vector<float> values;
    /// Index-to-world in OpenVDB's row-vector convention (world = ijk * M).
    openvdb::math::Mat4d indexToWorld = openvdb::math::Mat4d::identity();
    /// The file the samples came from where it is not the file named to the reader (the data
    /// file of a detached NRRD header); empty otherwise.
    std::string dataPath;
    double at(int64_t x, int64_t y, int64_t z) const
    {
        return values[size_t((z * dims[1] + y) * dims[0] + x)];
    }
};

struct RawSpec {
    std::array<int64_t, 3> dims{{0, 0, 0}};
    SampleType type = SampleType::UInt8;
    bool bigEndian = false;
    std::array<double, 3> spacing{{1.0, 1.0, 1.0}};
    uint64_t offset = 0; ///< header bytes to skip
};

/// A headerless dump: the file must hold exactly offset + dims product x sample size bytes.
DenseVolume readRaw(const std::string& path, const RawSpec& spec);
/// NRRD (.nrrd attached, .nhdr detached), raw or gzip encoding, 3-D scalar.
DenseVolume readNrrd(const std::string& path);
/// NIfTI-1 (.nii, .nii.gz), either byte order, sform / qform / pixdim geometry, scl_slope.
DenseVolume readNifti(const std::string& path);
/// By extension (.raw needs @a raw; .nrrd/.nhdr; .nii/.nii.gz). @throw ValueError otherwise.
DenseVolume readVolume(const std::string& path, const RawSpec* raw);

/// Upper bound on voxels a reader accepts (2^34: 64 GB of float).
constexpr int64_t kMaxVoxels = int64_t(1) << 34;

} // namespace io
} // namespace tsvdb
