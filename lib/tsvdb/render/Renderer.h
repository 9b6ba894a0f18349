// SPDX-License-Identifier: Apache-2.0
/// @file Renderer.h
/// @brief Ray casting of T-spline models (METHOD.md 8): empty-space skipping through Embree
/// block boxes, Newton-refined boundary intersection, uniform or adaptive sampling and
/// front-to-back emission-absorption compositing with opacity correction.
///
/// Along each ray the medium is where the boundary field (opacity, density, or the transfer
/// function's opacity) is at least a threshold s. The integral is taken by the trapezoidal
/// rule over nodes that are: the ends of each block interval, the march samples, and the
/// points where the boundary field crosses s, found by Newton's method on the field along
/// the ray (bracketed by the samples on either side, bisection as fallback). So silhouettes
/// are exact to the Newton tolerance whatever the step, and per segment
///   alpha_c = 1 - exp(-(kappa_c(a) + kappa_c(b)) / 2 * (b - a))
/// uses the actual segment length: the image does not depend on the step beyond
/// quadrature error. Distances are in index (voxel) units along the ray, as in vdb_render.
///
/// Shading modes:
/// - Emission: colour attribute c and opacity attribute O (opacity per voxel of path):
///   kappa = -ln(1 - O), emission c.
/// - Transfer: a scalar attribute classified by a TransferFunction.
/// - Scatter: vdb_render's dense-volume model (single scattering of a directional light,
///   kappa_c = (scatter_c + absorb_c) density, emission = albedo * shadow transmittance),
///   with the shadow transmittance precomputed once (ShadowGrid).
/// - Surface: the isosurface of the scalar at RenderSettings::isovalue, found by the same
///   Newton crossing, lit with the normal from the model's exact gradient (no finite
///   differences): colour = albedo (the colour attribute there, if the model has one, else
///   white) x (0.3 |n . d| + lightColor max(0, n . l)), a headlight as in vdb_render's
///   diffuse level-set shader plus the directional light. n faces the camera (two-sided).
///   The inside is the side of the isovalue that the background is not on.
///
/// Pixels are computed independently (TBB over 16 x 16 tiles, a deterministic per-pixel
/// jitter of the sample offsets against banding): bit-identical for any thread count.
#pragma once

#include <tsvdb/model/TSplineVolume.h>
#include <tsvdb/render/Camera.h>
#include <tsvdb/render/TransferFunction.h>

#include <openvdb/openvdb.h>

#include <array>
#include <atomic>
#include <cstdint>
#include <functional>
#include <limits>
#include <memory>
#include <string>
#include <vector>

namespace tsvdb {
namespace render {

enum class Shading { Auto, Emission, Transfer, Scatter, Surface };
enum class Sampling { Uniform, Adaptive };
const char* shadingName(Shading s);

/// A pixel window, inclusive bounds; empty (x0 > x1) = the whole image.
struct PixelWindow {
    int x0 = 0, x1 = -1, y0 = 0, y1 = -1;
    bool empty() const { return x0 > x1 || y0 > y1; }
};

struct RenderSettings {
    Shading shading = Shading::Auto;
    std::string attribute; ///< opacity / density / transfer input ("" = pick, see pickAttributes)
    std::string color;     ///< colour attribute of Emission shading ("" = pick)
    TransferFunction transfer;

    /// @name vdb_render's dense-volume settings (Scatter shading), same defaults
    /// @{
    Vec3d absorb{0.1, 0.1, 0.1}, scatter{1.5, 1.5, 1.5};
    Vec3d lightDir{0.3, 0.3, 0.0}; ///< toward the light, world space
    Vec3d lightColor{0.7, 0.7, 0.7};
    double gain = 0.2, cutoff = 0.005;
    double step = 1.0;       ///< primary step (voxels); tau0 of adaptive sampling
    double shadowStep = 3.0; ///< where the shadow integral starts (see ShadowGrid.h)
    double shadowGrid = 2.0; ///< spacing of the precomputed shadow grid (voxels)
    /// @}

    double threshold = 1e-3;  ///< boundary opacity s of Emission / Transfer (Scatter: cutoff)
    /// Surface shading: the isovalue (NaN: the middle of the scalar's value range, from the
    /// fit statistics: 0.5 for a fog volume, about 0 for a level set).
    double isovalue = std::numeric_limits<double>::quiet_NaN();
    double opacityScale = 1.0; ///< multiplies extinction in Emission / Transfer
    Sampling sampling = Sampling::Uniform;
    /// Adaptive sampling thresholds on the local fitting error (fractions of the range);
    /// negative = from the model's stored statistics: d1 = mean, d2 = (mean + max) / 2.
    double d1 = -1.0, d2 = -1.0;
    bool jitter = true;
    bool skip = true;         ///< empty-space skipping (false: march the whole domain box)
    int skipBoxSize = 8;      ///< edge of the skipping boxes in voxels (1, 2, 4 or 8 = a block)
    /// With skipping: a sample whose cell's upper bound of the scalar (BrickField::upperBound)
    /// keeps it below the threshold is not evaluated, unless a boundary crossing needs its
    /// value (the image is the same bits either way). Not for transfer functions, whose
    /// opacity need not grow with the value.
    bool cellBounds = true;
    double newtonTolerance = 1e-4; ///< voxels (Newton converges quadratically: the last step is far smaller)
    /// Newton tolerance for the crossings after a ray's first (exits and re-entries): they
    /// only end compositing segments, where an error dt changes alpha by about kappa dt, while
    /// the first defines Z. The step taken after the test makes the error far smaller still.
    double newtonLaterTolerance = 1e-2;
    int newtonMaxIterations = 20;
    std::array<double, 4> background{0.0, 0.0, 0.0, 0.0}; ///< premultiplied RGBA
    PixelWindow window;       ///< pixels to render (data window)
    bool aovs = false;        ///< also fill samples and transmittance (Surface: normals) per pixel
    /// Label grid (tsclassify): where set, the material takes the colour palette[label - 1]
    /// (cycled) and unlabelled voxels (0) are not rendered (thesis Fig. 13).
    openvdb::Int32Grid::ConstPtr labels;
    std::vector<Vec3d> palette;
    /// Called with the fraction done, from the calling thread or a worker (serialised).
    std::function<void(double)> progress;
    /// Polled once per 16 x 16 tile, from the workers (so it must be thread-safe); when it
    /// returns true, the remaining tiles are skipped and render() throws tsvdb::Cancelled.
    std::function<bool()> cancel;

    /// Empty if valid, else what is wrong.
    std::string validate() const;
};

/// Which attributes a render uses; filled by pickAttributes.
struct AttributeChoice {
    Shading shading = Shading::Auto;
    int scalar = -1; ///< opacity / density / transfer input
    int color = -1;  ///< Emission only
};

/// Resolve Auto shading and default attribute names: a transfer function means Transfer; a
/// model with a colour (Vec3) and a scalar attribute renders by Emission; else Scatter. The
/// scalar is the one named "opacity", "density", "alpha" or the first Float attribute; the
/// colour "Cd", "color", "colour", "rgb" or the first Vec3. @throw LookupError / ValueError.
AttributeChoice pickAttributes(const model::TSplineVolume& model, const RenderSettings& s);

/// The index box (voxel centres, inclusive) of the active voxels of @a attribute's source
/// grid: from the model's metadata (grid.NAME.active_bbox), else the active blocks, else the
/// domain. Its centre is where tsrender's default camera looks.
openvdb::BBoxd activeIndexBox(const model::TSplineVolume& model, const std::string& attribute);
/// The index box (voxel centres, inclusive) of the model's active blocks, or of its domain
/// when it has no mask: where it can differ from the background.
openvdb::BBoxd activeBlocksIndexBox(const model::TSplineVolume& model);

struct RenderStats {
    uint64_t rays = 0, samples = 0, evaluations = 0;
    uint64_t newtonSolves = 0, newtonIterations = 0, newtonFailures = 0;
    uint64_t boundSkips = 0; ///< samples bounded below the threshold, not evaluated (cellBounds)
    uint64_t blocks = 0, visibleBlocks = 0; ///< active blocks; skipping boxes in the BVH
    double setupSeconds = 0.0, renderSeconds = 0.0;
    size_t shadowGridPoints = 0;
    size_t shadowGridEvaluated = 0; ///< of those, points whose density was evaluated (lazy columns)
    /// The rendered attributes' evaluation form (model/BrickField.h): 8^3 blocks, of those the
    /// blocks with a brick of coefficients (not constant), and the bytes they hold.
    size_t fieldBlocks = 0, fieldBricks = 0, fieldBytes = 0;
    /// Of the bricks, those summed (a model read for evaluation only sums a brick on its
    /// first evaluation: those of the blocks the render reached).
    size_t fieldBricksBuilt = 0;
    /// Of the bricks, those stored in 16 bits, and the bound of the error that adds to the
    /// rendered values (largest over attributes and channels), in % of the attribute's value
    /// range from its fit statistics (absolute where an attribute has none).
    size_t fieldQuantisedBricks = 0;
    double fieldQuantisationError = 0.0;
};

/// Rendered pixels of the data window (row-major, top row first).
struct Image {
    int fullWidth = 0, fullHeight = 0;
    PixelWindow window; ///< data window inside the full frame (inclusive)
    std::vector<float> rgba;          ///< premultiplied, 4 per pixel
    std::vector<float> depth;         ///< Z: world distance along the ray to the first boundary; +inf if none
    std::vector<float> samples;       ///< AOV: samples along the ray (when asked)
    std::vector<float> transmittance; ///< AOV: mean transmittance before the background
    std::vector<float> normal;        ///< AOV, Surface shading: world normal (3 per pixel, facing the camera; 0 without a hit)
    int width() const { return window.x1 - window.x0 + 1; }
    int height() const { return window.y1 - window.y0 + 1; }
};

class Renderer {
public:
    /// Prepare a render of @a model: attribute choice, per-block bounds, the Embree scene and,
    /// for Scatter shading, the shadow grid. @throw ValueError / LookupError on bad settings.
    Renderer(const model::TSplineVolume& model, const RenderSettings& settings, bool threaded = true);
    ~Renderer();

    const AttributeChoice& choice() const { return mChoice; }
    /// Adaptive-sampling thresholds in effect (fractions of the range).
    double d1() const { return mD1; }
    double d2() const { return mD2; }
    /// The centre of the active voxels (world space): vdb_render's default camera target.
    Vec3d defaultTarget() const;

    Image render(const Camera& camera, RenderStats* stats = nullptr, bool threaded = true) const;

private:
    struct Impl;
    std::unique_ptr<Impl> mImpl;
    AttributeChoice mChoice;
    double mD1 = 0.0, mD2 = 0.0;
};

} // namespace render
} // namespace tsvdb
