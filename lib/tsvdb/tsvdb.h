// SPDX-License-Identifier: Apache-2.0
/// @file tsvdb.h
/// @brief The one header for applications: fit OpenVDB grids into a T-spline model, read and
/// write .ts files, sample a model (ModelSampler), bake it back into grids and render it.
///
/// @code
/// #include <tsvdb/tsvdb.h>
/// openvdb::initialize();
/// tsvdb::FitOptions fo;                  // vdb2ts's defaults: 1% of the range, compact coding
/// tsvdb::TSplineVolume model = tsvdb::fitGrid(*densityGrid, fo);
/// tsvdb::write(model, "density.ts");
/// tsvdb::ModelSampler<float> s(model, "density");
/// float v = s.wsSample(openvdb::Vec3d(0.5, 0.0, 0.0));
/// openvdb::FloatGrid::Ptr back = tsvdb::bake<openvdb::FloatGrid>(model, "density", *densityGrid);
/// tsvdb::render::Image img = tsvdb::renderImage(model, tsvdb::RenderOptions());
/// @endcode
/// (fitGrid and renderImage: the names fit and render are the namespaces of the parts.)
///
/// The library never prints and never exits: errors are exceptions derived from
/// tsvdb::Exception (Exception.h) whose message names the grid, file or value at fault;
/// progress and cancellation go through the callbacks of the options. Results do not depend
/// on the thread count. Work runs in the caller's TBB arena (limit it with tbb::task_arena or
/// tbb::global_control).
#pragma once

#include <tsvdb/Exception.h>
#include <tsvdb/ModelSampler.h>
#include <tsvdb/Version.h>
#include <tsvdb/fit/Fitter.h>
#include <tsvdb/fit/Materials.h>
#include <tsvdb/io/ModelInfo.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbBake.h>
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/model/TSplineVolume.h>
#include <tsvdb/render/Camera.h>
#include <tsvdb/render/ImageIo.h>
#include <tsvdb/render/Renderer.h>

#include <openvdb/openvdb.h>

#include <functional>
#include <string>
#include <vector>

namespace tsvdb {

using model::TSplineVolume;

/// Options of fitGrid(s): those of each attribute's fit (fit::FitOptions: tolerance, smoothing,
/// refinement, solver), with vdb2ts's defaults (compact, quantised coding), and the ones of a
/// fit of several grids into one model.
struct FitOptions : fit::FitOptions {
    FitOptions() { quantise = true; }

    /// Whether the grids are fitted at the same time (faster on few cores; holds every
    /// grid's system at once) or one after another. Auto: together when their sample voxels
    /// total at most twice solveBlockSize (always with solveBlockSize 0). The model is the same.
    enum class Concurrency { Auto, Together, OneAtATime };
    Concurrency concurrency = Concurrency::Auto;
    /// Voxels with a NaN or Inf value are not samples (by default they are an error).
    bool skipNonFinite = false;
    /// Whether the model keeps the grids' active voxels as its voxel mask (ActiveBlocks): it
    /// is then the background at every voxel no grid has active, as the source is, and the
    /// fit fits the active voxels only, free of the step to the background at the edge of
    /// the active region (a crop, a hard mask), which otherwise takes 1-voxel cells all
    /// along it. Off: every voxel of an active leaf is a sample, the inactive ones at the
    /// background. Auto: on where a grid's edge is a step in nearly all partial blocks
    /// (fit::maskEdgeStepShare), off where the data fall to the background there anyway
    /// (a fog volume's rim), where the mask would only add its own bytes.
    enum class VoxelMask { Auto, On, Off };
    VoxelMask voxelMask = VoxelMask::Auto;
    /// Whether the model splits the volume into materials (fit/Materials.h) and fits each
    /// on its own, with its voxels as its voxel mask: the steps between materials then cost
    /// no control points. The materials are the connected regions without a jump of
    /// materialOptions.jump between neighbours in any grid. On: split wherever two or more
    /// regions of materialOptions.minVoxels are found. Auto: only where such regions also
    /// hold materialOptions.minCoverage of the voxels (a heterogeneous object of distinct
    /// materials; not a fog volume's ramp or an MRI, whose data vary steeply all over).
    /// A model of materials always has a voxel mask (its labelled voxels), whatever voxelMask says.
    enum class Materials { Auto, On, Off };
    Materials materials = Materials::Auto;
    fit::MaterialOptions materialOptions;
    /// Called after each refinement round of each grid, with the grid's name, in a model of
    /// materials with its part's too ("Cd (material 2/4)") (replaces fit::FitOptions::progress).
    /// Grids fitted at the same time call it from their threads.
    std::function<void(const std::string& grid, int iteration, const model::IterationStats&)> progress;
    /// Timing detail per phase, with the grid's name (replaces fit::FitOptions::log).
    std::function<void(const std::string& grid, const std::string& line)> log;
};

/// Fit every grid of @a grids (FloatGrid, DoubleGrid or Vec3SGrid, sharing one linear
/// transform) into one model over the bounding box of their active voxels, one attribute per
/// grid, named after the grid ("grid0", "grid1", ... for unnamed ones). The model records
/// each grid's value type, class and active bounding box in its metadata (grid.NAME.*), so
/// that bake() and ts2vdb give it back as it came. The grids are not modified.
/// @throw ValueError naming the grid (unsupported type, non-linear or differing transform,
/// no active voxel, NaN/Inf values), ResourceError (FitOptions::maxMemoryBytes), Cancelled.
TSplineVolume fitGrids(const openvdb::GridCPtrVec& grids, const FitOptions& options = FitOptions());
TSplineVolume fitGrids(const openvdb::GridPtrVec& grids, const FitOptions& options = FitOptions());
/// Fit one grid.
TSplineVolume fitGrid(const openvdb::GridBase& grid, const FitOptions& options = FitOptions());

/// Read a .ts model. @throw IoError / FormatError naming @a path.
TSplineVolume read(const std::string& path, const io::ReadOptions& options = io::ReadOptions());
/// Write a .ts model atomically (a temporary file renamed into place). @throw IoError.
void write(const TSplineVolume& model, const std::string& path, const io::WriteOptions& options = io::WriteOptions());

/// Bake attribute @a attribute of @a model into a new grid of type GridT (FloatGrid or
/// DoubleGrid for a scalar attribute, Vec3SGrid or Vec3DGrid for a colour) at the active
/// voxels and tiles of @a like, with @a like's transform: the model resampled onto another
/// grid's topology. The grid takes the attribute's name, background and source grid class.
/// @throw LookupError (attribute), ValueError (channel count against GridT).
template <typename GridT>
typename GridT::Ptr bake(const TSplineVolume& model, const std::string& attribute, const openvdb::GridBase& like);
/// Bake into the voxels of index box @a bbox (inclusive) of transform @a xform (any linear
/// map: another voxel size, a rotation) that fall inside the model's active blocks; voxels
/// within @a backgroundTolerance of the value range of the background stay inactive (0 keeps
/// every one), so the grid is as sparse as the model.
template <typename GridT>
typename GridT::Ptr bake(const TSplineVolume& model, const std::string& attribute, const openvdb::math::Transform& xform,
                         const openvdb::CoordBBox& bbox, double backgroundTolerance = 1e-3);

/// Options of renderImage(): the renderer's (render::RenderSettings, tsrender's flags) and the
/// camera's (render::CameraSettings, vdb_render's flags and defaults).
struct RenderOptions {
    render::RenderSettings settings;
    render::CameraSettings camera;
    /// Unless camera.lookat is set: aim the camera at the centre of the active voxels, as
    /// tsrender does without -rotate or -lookat (false: use camera.rotate).
    bool aimAtCentre = true;
    /// Move the camera back from the target, along its view direction, until the bounding
    /// sphere of the active region, with a 5% margin, fills the smaller field of view (the
    /// camera's direction is kept; its distance is replaced). Off by default, as in vdb_render, whose camera stays where it is put.
    bool frame = false;
    bool threaded = true;
    /// When set, receives the render's statistics.
    render::RenderStats* stats = nullptr;
};

/// Render @a model. @throw ValueError / LookupError on bad settings, Cancelled.
render::Image renderImage(const TSplineVolume& model, const RenderOptions& options = RenderOptions());

/// The camera settings renderImage() uses for @a options on @a model (aim and framing applied).
render::CameraSettings cameraFor(const TSplineVolume& model, const RenderOptions& options);

extern template openvdb::FloatGrid::Ptr bake<openvdb::FloatGrid>(const TSplineVolume&, const std::string&, const openvdb::GridBase&);
extern template openvdb::DoubleGrid::Ptr bake<openvdb::DoubleGrid>(const TSplineVolume&, const std::string&, const openvdb::GridBase&);
extern template openvdb::Vec3SGrid::Ptr bake<openvdb::Vec3SGrid>(const TSplineVolume&, const std::string&, const openvdb::GridBase&);
extern template openvdb::Vec3DGrid::Ptr bake<openvdb::Vec3DGrid>(const TSplineVolume&, const std::string&, const openvdb::GridBase&);
extern template openvdb::FloatGrid::Ptr bake<openvdb::FloatGrid>(const TSplineVolume&, const std::string&,
                                                                  const openvdb::math::Transform&, const openvdb::CoordBBox&, double);
extern template openvdb::DoubleGrid::Ptr bake<openvdb::DoubleGrid>(const TSplineVolume&, const std::string&,
                                                                    const openvdb::math::Transform&, const openvdb::CoordBBox&, double);
extern template openvdb::Vec3SGrid::Ptr bake<openvdb::Vec3SGrid>(const TSplineVolume&, const std::string&,
                                                                  const openvdb::math::Transform&, const openvdb::CoordBBox&, double);
extern template openvdb::Vec3DGrid::Ptr bake<openvdb::Vec3DGrid>(const TSplineVolume&, const std::string&,
                                                                  const openvdb::math::Transform&, const openvdb::CoordBBox&, double);

} // namespace tsvdb
