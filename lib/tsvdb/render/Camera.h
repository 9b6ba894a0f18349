// SPDX-License-Identifier: Apache-2.0
/// @file Camera.h
/// @brief The camera of tsrender: the cameras of vdb_render (OpenVDB's
/// tools::PerspectiveCamera and tools::OrthographicCamera), with the same parameters,
/// defaults, meanings and rays, so a pipeline can switch renderers by changing the program
/// name. The rays are computed here with OpenVDB's own maps and in the same order of
/// operations, so they are bit for bit OpenVDB's (TestRender checks it), without the
/// pixel buffer OpenVDB's cameras take their raster size from (16 bytes per pixel, never
/// written here: 33 MB at 1920x1080).
#pragma once

#include <openvdb/version.h>
#include <openvdb/math/Ray.h>
#include <openvdb/math/Vec3.h>

#include <limits>
#include <memory>
#include <string>

namespace tsvdb {
namespace render {

using Vec3d = openvdb::math::Vec3d;

/// Camera parameters as vdb_render takes them (its defaults).
struct CameraSettings {
    bool perspective = true;
    int width = 1920, height = 1080;
    double aperture = 41.2136; ///< mm
    double focal = 50.0;       ///< mm
    double frame = 1.0;        ///< orthographic frame width, world units
    double znear = 1.0e-3, zfar = std::numeric_limits<float>::max();
    Vec3d rotate{0.0};    ///< degrees about X, then Y, then Z
    Vec3d translate{0.0};
    bool lookat = false;  ///< aim at @c target (with @c up) instead of using @c rotate
    Vec3d target{0.0};
    Vec3d up{0.0, 1.0, 0.0};

    /// Empty if valid, else what is wrong.
    std::string validate() const;
    /// vdb_render's conversions between field of view (degrees) and focal length.
    static double fovToFocal(double fovDegrees, double aperture);
    static double focalToFov(double focal, double aperture);
};

/// A primary ray in world space: unit direction, valid parameter range [t0, t1].
struct WorldRay {
    Vec3d eye, dir;
    double t0 = 0.0, t1 = 0.0;
};

class Camera {
public:
    explicit Camera(const CameraSettings& s);
    ~Camera();
    Camera(const Camera&) = delete;
    Camera& operator=(const Camera&) = delete;

    int width() const { return mSettings.width; }
    int height() const { return mSettings.height; }
    const CameraSettings& settings() const { return mSettings; }
    /// The ray through raster position (i + di, j + dj); (0.5, 0.5) is a pixel centre, j = 0
    /// the top row.
    WorldRay ray(int i, int j, double di = 0.5, double dj = 0.5) const;
    /// The ray through the centre of the image: where the camera is and where it looks.
    WorldRay centreRay() const;

private:
    struct Impl;
    CameraSettings mSettings;
    std::unique_ptr<Impl> mImpl;
};

} // namespace render
} // namespace tsvdb
