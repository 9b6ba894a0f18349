// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/Camera.h>

#include <tsvdb/Exception.h>

#include <openvdb/math/Maps.h>
#include <openvdb/math/Math.h>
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

/// OpenVDB's BaseCamera and its two cameras, less the Film: the raster size is the
/// settings', every expression as OpenVDB evaluates it.
struct Camera::Impl {
    bool perspective = true;
    double width = 1.0, height = 1.0; ///< the raster, in pixels
    double scaleWidth = 1.0, scaleHeight = 1.0;
    openvdb::math::Ray<double> ray;
    openvdb::math::AffineMap screenToWorld;

    void initRay(double t0, double t1)
    {
        ray.setTimes(t0, t1);
        ray.setEye(screenToWorld.applyMap(Vec3d(0.0)));
        ray.setDir(screenToWorld.applyJacobian(Vec3d(0.0, 0.0, -1.0)));
    }
    Vec3d rasterToScreen(double i, double j, double z) const
    {
        return Vec3d((2 * i / width - 1) * scaleWidth, (1 - 2 * j / height) * scaleHeight, z);
    }
};

Camera::Camera(const CameraSettings& s) : mSettings(s), mImpl(new Impl)
{
    const std::string err = s.validate();
    if (!err.empty()) throw ValueError("camera: " + err);
    Impl& c = *mImpl;
    c.perspective = s.perspective;
    c.width = double(size_t(s.width));
    c.height = double(size_t(s.height));
    // PerspectiveCamera: half the frame over the focal length; OrthographicCamera: half the
    // frame width.
    c.scaleWidth = s.perspective ? 0.5 * s.aperture / s.focal : 0.5 * s.frame;
    c.scaleHeight = c.scaleWidth * c.height / c.width;
    constexpr double pi = openvdb::math::pi<double>();
    c.screenToWorld.accumPostRotation(openvdb::math::X_AXIS, s.rotate[0] * pi / 180.0);
    c.screenToWorld.accumPostRotation(openvdb::math::Y_AXIS, s.rotate[1] * pi / 180.0);
    c.screenToWorld.accumPostRotation(openvdb::math::Z_AXIS, s.rotate[2] * pi / 180.0);
    c.screenToWorld.accumPostTranslation(s.translate);
    c.initRay(s.znear, s.zfar);
    if (s.lookat) { // BaseCamera::lookAt: -z toward the target, y in the plane of up
        const Vec3d orig = c.screenToWorld.applyMap(Vec3d(0.0));
        const Vec3d dir = orig - s.target;
        try {
            openvdb::math::Mat4d xform = openvdb::math::aim<openvdb::math::Mat4d>(dir, s.up);
            xform.postTranslate(orig);
            c.screenToWorld = openvdb::math::AffineMap(xform);
            c.initRay(c.ray.t0(), c.ray.t1());
        } catch (...) { // a degenerate aim (target at the eye, up along the view) keeps the rotation
        }
    }
}

Camera::~Camera() = default;

WorldRay Camera::ray(int i, int j, double di, double dj) const
{
    const Impl& c = *mImpl;
    openvdb::math::Ray<double> r(c.ray);
    const double x = double(size_t(i)) + di, y = double(size_t(j)) + dj;
    if (c.perspective) {
        Vec3d dir = c.rasterToScreen(x, y, -1.0);
        dir = c.screenToWorld.applyJacobian(dir);
        dir.normalize();
        r.scaleTimes(1.0 / dir.dot(r.dir()));
        r.setDir(dir);
    } else {
        r.setEye(c.screenToWorld.applyMap(c.rasterToScreen(x, y, 0.0)));
    }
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
