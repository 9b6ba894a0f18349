// SPDX-License-Identifier: Apache-2.0
/// @file SampleSource.h
/// @brief Where fitting data comes from: values at integer voxel positions, and which voxels
/// are samples at all. The VDB implementation follows METHOD.md section 5: active voxels and
/// active tiles are samples with their values; inactive voxels inside active leaves are
/// samples carrying the background value, unless a voxel mask says the model is the
/// background there anyway; everything else is not a sample.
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
        /// The value the least-squares data term fits at @a ijk: the sample, or (a source with
        /// a voxel mask) a stand-in at a masked voxel of an active leaf, where the model is
        /// the background whatever it holds. Where the leaf's mask edge is a step (a crop, a
        /// hard mask), the stand-in extends the leaf's samples (each masked voxel takes the
        /// nearest sample's value along z, then y, then x), so the spline need not follow the
        /// step; elsewhere it is the background, as the source holds there. A stand-in is no
        /// sample: the errors and the statistics never see it. It keeps the spline defined
        /// past the mask edge, so the normal matrix stays as well conditioned as with every
        /// voxel of a leaf sampled (without it, CG takes several times the iterations).
        /// Default: at().
        virtual bool dataAt(const openvdb::Coord& ijk, double* values) { return at(ijk, values); }
    };
    virtual ~SampleSource() = default;
    virtual int channels() const = 0;
    virtual std::unique_ptr<Cursor> cursor() const = 0;
    /// Bounding box of all samples (inclusive voxel coordinates).
    virtual openvdb::CoordBBox bbox() const = 0;
    /// Voxel boxes that may hold samples (VDB leaves and active tiles); samples lie only in them.
    virtual std::vector<openvdb::CoordBBox> regions() const = 0;
    /// Whether the source reads through a voxel mask (Cursor::dataAt may then differ from at).
    virtual bool hasVoxelMask() const { return false; }
};

/// Samples of a FloatGrid, DoubleGrid or Vec3SGrid. @throw ValueError for other types.
/// With @a voxelMask (the model's voxel mask: ActiveBlocks::voxelMask), the inactive voxels
/// of active leaves are samples only where the mask is active (where another grid of the
/// model is active): the model is the background at every other voxel whatever its
/// control values, so they are no data to fit. The mask must outlive the source.
std::unique_ptr<SampleSource> makeGridSource(openvdb::GridBase::ConstPtr grid,
                                             const openvdb::MaskTree* voxelMask = nullptr);

/// The share of @a grid's leaves with voxels outside @a voxelMask whose mask edge is a step
/// (Cursor::dataAt); 0 if no leaf has such voxels. fitGrids keeps a voxel mask where the
/// edge is a step almost everywhere: there it saves the control points that would follow
/// the step; where the data fall to the background at the edge anyway, it would only cost
/// its own bytes.
double maskEdgeStepShare(const openvdb::GridBase& grid, const openvdb::MaskTree& voxelMask);

/// A view of @a src in which voxels with a NaN or Inf channel are not samples.
std::unique_ptr<SampleSource> skipNonFinite(const SampleSource& src);

/// The background value of a float, double or vec3s grid, per channel ({0} for other types).
std::vector<double> gridBackground(const openvdb::GridBase& grid);

/// Whether a grid's value type can be fitted, and the channel count it gives (0 if not).
int fittableChannels(const openvdb::GridBase& grid);

} // namespace fit
} // namespace tsvdb
