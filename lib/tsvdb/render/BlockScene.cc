// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/BlockScene.h>

#include <tsvdb/Exception.h>

#include <embree3/rtcore.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

namespace tsvdb {
namespace render {

bool clipRayToBox(const Box& b, const Vec3d& org, const Vec3d& dir, double tnear, double tfar,
                  double& t0, double& t1)
{
    double lo = tnear, hi = tfar;
    for (int a = 0; a < 3; ++a) {
        if (dir[a] == 0.0) {
            if (org[a] < b.lo[a] || org[a] > b.hi[a]) return false;
            continue;
        }
        const double inv = 1.0 / dir[a];
        double ta = (b.lo[a] - org[a]) * inv, tb = (b.hi[a] - org[a]) * inv;
        if (ta > tb) std::swap(ta, tb);
        lo = std::max(lo, ta);
        hi = std::min(hi, tb);
        if (lo > hi) return false;
    }
    t0 = lo;
    t1 = hi;
    return true;
}

namespace {

/// Per-query data riding behind Embree's context (the documented extension pattern).
struct QueryContext {
    RTCIntersectContext context;
    const Box* boxes;
    Vec3d org, dir; // double-precision copy of the ray: intervals are computed in double
    double tnear, tfar;
    std::vector<Interval>* hits;
};

void boundsCallback(const RTCBoundsFunctionArguments* args)
{
    const Box& b = static_cast<const Box*>(args->geometryUserPtr)[args->primID];
    RTCBounds* o = args->bounds_o;
    // Round outwards so the float BVH never clips a box.
    o->lower_x = std::nextafter(float(b.lo[0]), -INFINITY);
    o->lower_y = std::nextafter(float(b.lo[1]), -INFINITY);
    o->lower_z = std::nextafter(float(b.lo[2]), -INFINITY);
    o->upper_x = std::nextafter(float(b.hi[0]), INFINITY);
    o->upper_y = std::nextafter(float(b.hi[1]), INFINITY);
    o->upper_z = std::nextafter(float(b.hi[2]), INFINITY);
}

void intersectCallback(const RTCIntersectFunctionNArguments* args)
{
    if (!args->valid[0]) return; // queries are single rays (rtcIntersect1)
    const QueryContext* q = reinterpret_cast<const QueryContext*>(args->context);
    double t0, t1;
    if (clipRayToBox(q->boxes[args->primID], q->org, q->dir, q->tnear, q->tfar, t0, t1))
        q->hits->push_back({t0, t1});
    // tfar is left unchanged: traversal goes on to every box along the ray.
}

void throwOnError(RTCDevice dev, const char* what)
{
    const RTCError e = rtcGetDeviceError(dev);
    if (e != RTC_ERROR_NONE)
        throw Exception(std::string("Embree: ") + what + " failed (error " + std::to_string(int(e)) + ")");
}

} // namespace

struct BlockScene::EmbreeState {
    RTCDevice device = nullptr;
    RTCScene scene = nullptr;
    ~EmbreeState()
    {
        if (scene) rtcReleaseScene(scene);
        if (device) rtcReleaseDevice(device);
    }
};

BlockScene::BlockScene(std::vector<Box> boxes) : mBoxes(std::move(boxes)), mEmbree(new EmbreeState)
{
    EmbreeState& e = *mEmbree;
    e.device = rtcNewDevice(nullptr);
    if (!e.device) throw Exception("Embree: cannot create a device");
    e.scene = rtcNewScene(e.device);
    rtcSetSceneFlags(e.scene, RTC_SCENE_FLAG_ROBUST);
    rtcSetSceneBuildQuality(e.scene, RTC_BUILD_QUALITY_HIGH);
    if (!mBoxes.empty()) {
        RTCGeometry geom = rtcNewGeometry(e.device, RTC_GEOMETRY_TYPE_USER);
        rtcSetGeometryUserPrimitiveCount(geom, unsigned(mBoxes.size()));
        rtcSetGeometryUserData(geom, mBoxes.data());
        rtcSetGeometryBoundsFunction(geom, boundsCallback, nullptr);
        rtcSetGeometryIntersectFunction(geom, intersectCallback);
        rtcCommitGeometry(geom);
        rtcAttachGeometry(e.scene, geom);
        rtcReleaseGeometry(geom);
    }
    rtcCommitScene(e.scene);
    throwOnError(e.device, "building the block BVH");
}

BlockScene::~BlockScene() = default;

void BlockScene::intervals(const Vec3d& org, const Vec3d& dir, double tnear, double tfar,
                           std::vector<Interval>& out, double mergeGap) const
{
    out.clear();
    if (mBoxes.empty() || !(tnear <= tfar)) return;
    QueryContext q;
    rtcInitIntersectContext(&q.context);
    q.boxes = mBoxes.data();
    q.org = org;
    q.dir = dir;
    q.tnear = tnear;
    q.tfar = tfar;
    q.hits = &out;

    RTCRayHit rh;
    rh.ray.org_x = float(org[0]);
    rh.ray.org_y = float(org[1]);
    rh.ray.org_z = float(org[2]);
    rh.ray.dir_x = float(dir[0]);
    rh.ray.dir_y = float(dir[1]);
    rh.ray.dir_z = float(dir[2]);
    // Widen the float range a little: the exact clip happens in double in the callback.
    rh.ray.tnear = float(std::max(0.0, tnear - 1e-3 * (1.0 + std::abs(tnear))));
    rh.ray.tfar = tfar >= double(std::numeric_limits<float>::max()) ? INFINITY
                                                                   : float(tfar * (1 + 1e-6) + 1e-3);
    rh.ray.time = 0.0f;
    rh.ray.mask = 0xFFFFFFFFu;
    rh.ray.id = 0;
    rh.ray.flags = 0;
    rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    rtcIntersect1(mEmbree->scene, &q.context, &rh);

    if (out.size() < 2) return;
    std::sort(out.begin(), out.end(), [](const Interval& a, const Interval& b) {
        return a.t0 < b.t0 || (a.t0 == b.t0 && a.t1 < b.t1);
    });
    size_t w = 0;
    for (size_t r = 1; r < out.size(); ++r) {
        if (out[r].t0 <= out[w].t1 + mergeGap)
            out[w].t1 = std::max(out[w].t1, out[r].t1);
        else
            out[++w] = out[r];
    }
    out.resize(w + 1);
}

} // namespace render
} // namespace tsvdb
