// SPDX-License-Identifier: Apache-2.0
/// @file SampleSource.h
/// @brief Where fitting data comes from: values at integer voxel positions, and which voxels
/// are samples at all. The VDB implementation follows METHOD.md section 5: active voxels and
/// active tiles are samples with their values; inactive voxels inside active leaves are
/// samples carrying the background value; everything else is not a sample.
#pragma once

#include <openvdb/openvdb.h>

#include <memory>
#include <string>
#include <vector>

namespace tsvdb {
namespace fit {

class SampleSource {
public:
    /// A per-thread reader (holds OpenVDB value accessors, which are not thread-safe).
    class Cursor {
    public:
        virtual ~Cursor() = default;
        /// Whether voxel @a ijk is a sample; if so its channel values go to @a values.
        virtual bool at(const openvdb::Coord& ijk, double* values) = 0;
    };
    virtual ~SampleSource() = default;
    virtual int channels() const = 0;
    virtual std::unique_ptr<Cursor> cursor() const = 0;
    /// Bounding box of all samples (inclusive voxel coordinates).
    virtual openvdb::CoordBBox bbox() const = 0;
    /// Voxel boxes that may hold samples (VDB leaves and active tiles); samples lie only in them.
    virtual std::vector<openvdb::CoordBBox> regions() const = 0;
};

/// Samples of a FloatGrid, DoubleGrid or Vec3SGrid. @throw ValueError for other types.
std::unique_ptr<SampleSource> makeGridSource(openvdb::GridBase::ConstPtr grid);

/// A view of @a src in which voxels with a NaN or Inf channel are not samples.
std::unique_ptr<SampleSource> skipNonFinite(const SampleSource& src);

/// The background value of a float, double or vec3s grid, per channel ({0} for other types).
std::vector<double> gridBackground(const openvdb::GridBase& grid);

/// Whether a grid's value type can be fitted, and the channel count it gives (0 if not).
int fittableChannels(const openvdb::GridBase& grid);

} // namespace fit
} // namespace tsvdb
