// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/Camera.h>

#include <tsvdb/Exception.h>

#include <openvdb/tools/RayTracer.h>

#include <cmath>
#include <sstream>

namespace tsvdb {
namespace render {

std::string CameraSettings::validate() const
{
    std::ostringstream os;
    if (width < 1 || height < 1 || width > 65536 || height > 65536)
        os << "expected a resolution between 1x1 and 65536x65536, got " << width << "x" << height;
    else if (!(znear > 0.0) || !(zfar > znear))
        os << "expected 0 < near < far, got near " << znear << ", far " << zfar;
    else if (perspective && (!(focal > 0.0) || !(aperture > 0.0) || !std::isfinite(focal) ||
                             !std::isfinite(aperture)))
        os << "expected a positive focal length and aperture, got " << focal << " and " << aperture;
    else if (!perspective && !(frame > 0.0 && std::isfinite(frame)))
        os << "expected a positive frame width, got " << frame;
    else if (lookat && up.lengthSqr() == 0.0)
        os << "expected a non-zero up vector";
    return os.str();
}

double CameraSettings::fovToFocal(double fov, double aperture)
{
    return openvdb::tools::PerspectiveCamera::fieldOfViewToFocalLength(fov, aperture);
}

double CameraSettings::focalToFov(double focal, double aperture)
{
    return openvdb::tools::PerspectiveCamera::focalLengthToFieldOfView(focal, aperture);
}

Camera::Camera(const CameraSettings& s) : mSettings(s)
{
    const std::string err = s.validate();
    if (!err.empty()) throw ValueError("camera: " + err);
    // OpenVDB's cameras take their raster size from a Film (its pixel buffer); we keep our own
    // image, so this Film's pixels are never written.
    mFilm.reset(new openvdb::tools::Film(size_t(s.width), size_t(s.height)));
    if (s.perspective)
        mCamera.reset(new openvdb::tools::PerspectiveCamera(*mFilm, s.rotate, s.translate, s.focal,
                                                            s.aperture, s.znear, s.zfar));
    else
        mCamera.reset(new openvdb::tools::OrthographicCamera(*mFilm, s.rotate, s.translate,
                                                             s.frame, s.znear, s.zfar));
    if (s.lookat) mCamera->lookAt(s.target, s.up);
}

Camera::~Camera() = default;

WorldRay Camera::ray(int i, int j, double di, double dj) const
{
    // OpenVDB's getRay takes integer pixel indices plus an offset in [0, 1).
    const openvdb::math::Ray<double> r = mCamera->getRay(size_t(i), size_t(j), di, dj);
    WorldRay w;
    w.eye = r.eye();
    w.dir = r.dir();
    w.t0 = r.t0();
    w.t1 = r.t1();
    return w;
}

WorldRay Camera::centreRay() const
{
    return ray(mSettings.width / 2, mSettings.height / 2, mSettings.width % 2 ? 0.5 : 0.0,
               mSettings.height % 2 ? 0.5 : 0.0);
}

} // namespace render
} // namespace tsvdb
