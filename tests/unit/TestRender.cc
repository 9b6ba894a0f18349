// SPDX-License-Identifier: Apache-2.0
/// @file TestRender.cc
/// @brief The renderer against closed forms: slab transmittance, a quadric iso-surface's
/// ray distances, the shadow integral; and its invariances (skipping, threads, crops, step).
#include <tsvdb/Exception.h>
#include <tsvdb/render/BlockScene.h>
#include <tsvdb/render/Camera.h>
#include <tsvdb/render/Renderer.h>
#include <tsvdb/render/ShadowGrid.h>
#include <tsvdb/render/TransferFunction.h>

#include <gtest/gtest.h>
#include <openvdb/tools/RayTracer.h>
#include <tbb/parallel_for.h>

#include <cmath>
#include <cstring>
#include <functional>
#include <random>
#include <set>

using namespace tsvdb;
using lattice::Coord;
using lattice::TLattice;
using model::Attribute;
using model::AttributeType;
using model::TSplineVolume;
using render::Vec3d;

namespace {

/// Control values from the blossom (polar form) of a separable quadratic: exact
/// reproduction of q(x) = k0 + sum_a ka (x_a - c_a)^2 by the (tensor-product) cubic B-spline.
double quadraticBlossom(const lattice::Anchor& an, double k0, const Vec3d& k, const Vec3d& c)
{
    double v = k0;
    for (int a = 0; a < 3; ++a) {
        const double t1 = an.knots[size_t(a)][1], t2 = an.knots[size_t(a)][2], t3 = an.knots[size_t(a)][3];
        const double bx2 = (t1 * t2 + t1 * t3 + t2 * t3) / 3.0, bx = (t1 + t2 + t3) / 3.0;
        v += k[a] * (bx2 - 2.0 * c[a] * bx + c[a] * c[a]);
    }
    return v;
}

/// A model over [0, n)^3 (uniform cells of @a cell voxels) with a scalar "opacity" whose
/// control values are @a f(anchor), and a colour "Cd" from @a col (or constant grey).
TSplineVolume makeModel(int n, int cell, const std::function<double(const lattice::Anchor&)>& f,
                        const std::function<Vec3d(const Vec3d&)>& col = nullptr)
{
    TSplineVolume m(Coord(0), n, Coord(1));
    TLattice lat = m.makeLattice();
    lat.refineUniform(cell);
    lat.build();
    Attribute o("opacity", AttributeType::Float, lat, {0.0});
    std::vector<double> cv(lat.anchorCount());
    for (size_t a = 0; a < cv.size(); ++a) cv[a] = f(lat.anchors()[a]);
    o.setControlValues(cv);
    m.addAttribute(std::move(o));
    Attribute c("Cd", AttributeType::Vec3, lat, {0.0, 0.0, 0.0});
    std::vector<double> cc(lat.anchorCount() * 3);
    for (size_t a = 0; a < lat.anchorCount(); ++a) {
        const Vec3d v = col ? col(lat.greville(a)) : Vec3d(0.5);
        for (int k = 0; k < 3; ++k) cc[a * 3 + size_t(k)] = v[k];
    }
    c.setControlValues(cc);
    m.addAttribute(std::move(c));
    return m;
}

render::CameraSettings orthoCamera(int w, int h, const Vec3d& eye, double frame)
{
    render::CameraSettings cs;
    cs.perspective = false;
    cs.width = w;
    cs.height = h;
    cs.translate = eye; // rotation 0: looks down -z
    cs.frame = frame;
    return cs;
}

/// A perspective camera (vdb_render's lens) at @a eye looking at @a target.
render::CameraSettings lookAtCamera(int w, int h, const Vec3d& eye, const Vec3d& target)
{
    render::CameraSettings cs;
    cs.width = w;
    cs.height = h;
    cs.translate = eye;
    cs.lookat = true;
    cs.target = target;
    return cs;
}

double psnr(const render::Image& a, const render::Image& b)
{
    double se = 0;
    for (size_t i = 0; i < a.rgba.size(); ++i) {
        const double d = std::clamp(double(a.rgba[i]), 0.0, 1.0) - std::clamp(double(b.rgba[i]), 0.0, 1.0);
        se += d * d;
    }
    const double mse = se / double(a.rgba.size());
    return mse > 0 ? 10 * std::log10(1.0 / mse) : 999.0;
}

} // namespace

TEST(TestRender, SlabTransmittanceIsExpMinusKappaL)
{
    const double O = 0.05; // opacity per voxel
    TSplineVolume m = makeModel(32, 8, [&](const lattice::Anchor&) { return O; });
    // Active blocks: every block with z in {1, 2}: material on index z in [7.5, 23.5].
    for (int x = 0; x < 4; ++x)
        for (int y = 0; y < 4; ++y)
            for (int z = 1; z <= 2; ++z) m.activeBlocks().setActive(openvdb::Coord(x, y, z));
    render::RenderSettings rs;
    rs.aovs = true;
    rs.threshold = 0.0;
    render::Renderer r(m, rs, false);
    ASSERT_EQ(r.choice().shading, render::Shading::Emission);
    const render::Camera cam(orthoCamera(8, 8, Vec3d(16, 16, 100), 20.0));
    const render::Image img = r.render(cam, nullptr, false);
    const double kappa = -std::log(1.0 - O), L = 16.0;
    const double T = std::exp(-kappa * L);
    for (size_t i = 0; i < img.transmittance.size(); ++i) {
        EXPECT_NEAR(img.transmittance[i], T, 1e-4);
        EXPECT_NEAR(img.rgba[i * 4 + 0], 0.5 * (1.0 - T), 1e-4); // emission c (1 - T)
        EXPECT_NEAR(img.rgba[i * 4 + 3], 1.0 - T, 1e-4);
        EXPECT_NEAR(img.depth[i], 100.0 - 23.5, 1e-4); // first medium point: the slab's top face
    }
}

TEST(TestRender, StepHalvingKeepsTheImage)
{
    // A smooth heterogeneous blob with varying colour: steps tau and tau / 2 agree (the alpha
    // of each step comes from extinction and the actual step length).
    const Vec3d c(32, 32, 32);
    TSplineVolume m = makeModel(
        64, 4, [&](const lattice::Anchor& an) { return quadraticBlossom(an, 0.12, Vec3d(-0.12 / 324.0), c); },
        [&](const Vec3d& g) { return Vec3d(g[0] / 64.0, g[1] / 64.0, 1.0 - g[2] / 64.0); });
    render::RenderSettings rs;
    rs.threshold = 0.0;
    rs.step = 1.0;
    render::CameraSettings cs = lookAtCamera(64, 48, Vec3d(68, 58, 98), c);
    const render::Camera cam(cs);
    render::Renderer coarse(m, rs, false);
    rs.step = 0.5;
    render::Renderer fine(m, rs, false);
    const render::Image a = coarse.render(cam, nullptr, false), b = fine.render(cam, nullptr, false);
    double maxA = 0;
    for (size_t i = 3; i < a.rgba.size(); i += 4) maxA = std::max(maxA, double(a.rgba[i]));
    EXPECT_GT(maxA, 0.5); // the blob is substantially opaque somewhere
    EXPECT_GE(psnr(a, b), 40.0);
}

TEST(TestRender, SkippingChangesNothingAndSavesEvaluations)
{
    // A small blob (radius 8) in a 128^3 domain: active blocks within 20 voxels of its centre.
    const Vec3d c(64, 60, 70);
    const double R = 8.0;
    TSplineVolume m = makeModel(128, 4, [&](const lattice::Anchor& an) {
        const Vec3d g(0.25 * (an.knots[0][1] + 2 * an.knots[0][2] + an.knots[0][3]) / 1.0,
                      0.25 * (an.knots[1][1] + 2 * an.knots[1][2] + an.knots[1][3]),
                      0.25 * (an.knots[2][1] + 2 * an.knots[2][2] + an.knots[2][3]));
        const double r2 = (g - c).lengthSqr() / (R * R);
        return r2 < 1.0 ? 0.4 * (1 - r2) * (1 - r2) : 0.0;
    });
    size_t active = 0;
    for (int x = 0; x < 16; ++x)
        for (int y = 0; y < 16; ++y)
            for (int z = 0; z < 16; ++z) {
                const Vec3d bc(8 * x + 3.5, 8 * y + 3.5, 8 * z + 3.5);
                if ((bc - c).length() < 20.0 + 7.0) {
                    m.activeBlocks().setActive(openvdb::Coord(x, y, z));
                    ++active;
                }
            }
    EXPECT_LT(double(active) / 4096.0, 0.10);
    render::RenderSettings rs;
    render::CameraSettings cs = lookAtCamera(48, 48, Vec3d(64, 200, 200), c);
    cs.focal = 120;
    const render::Camera cam(cs);
    render::RenderStats s1, s2;
    const render::Image a = render::Renderer(m, rs, false).render(cam, &s1, false);
    rs.skip = false;
    const render::Image b = render::Renderer(m, rs, false).render(cam, &s2, false);
    double maxDiff = 0, maxAlpha = 0;
    for (size_t i = 0; i < a.rgba.size(); ++i) maxDiff = std::max(maxDiff, std::abs(double(a.rgba[i]) - b.rgba[i]));
    for (size_t i = 3; i < a.rgba.size(); i += 4) maxAlpha = std::max(maxAlpha, double(a.rgba[i]));
    EXPECT_GT(maxAlpha, 0.3);
    EXPECT_LE(maxDiff, 1e-6);
    EXPECT_GE(double(s2.evaluations), 3.0 * double(s1.evaluations))
        << "skip " << s1.evaluations << " vs no-skip " << s2.evaluations;
    // Visible boxes merge (2x2x2 into one) into fewer BVH primitives, 2-voxel sub-boxes too;
    // the union and so the image stay the same.
    EXPECT_LT(s1.visibleBlocks, active) << "interior blocks merge into larger boxes";
    rs.skip = true;
    rs.skipBoxSize = 2;
    render::RenderStats s3;
    const render::Image c2 = render::Renderer(m, rs, false).render(cam, &s3, false);
    double maxDiff2 = 0;
    for (size_t i = 0; i < c2.rgba.size(); ++i)
        maxDiff2 = std::max(maxDiff2, std::abs(double(c2.rgba[i]) - b.rgba[i]));
    EXPECT_LE(maxDiff2, 1e-6);
    EXPECT_LE(s3.evaluations, s1.evaluations);
}

TEST(TestRender, CellBoundsChangeNoBitAndSaveEvaluations)
{
    // A fog ball with a sharp edge (0 outside, a steep ramp to 0.9) on 2-voxel cells: the
    // samples in front of it are bounded below the threshold by their cells, not evaluated;
    // the image (RGBA and depth) is the same bits, in scatter, emission and surface shading.
    const Vec3d c(32, 30, 34);
    TSplineVolume m = makeModel(64, 2, [&](const lattice::Anchor& an) {
        const Vec3d g(an.knots[0][2], an.knots[1][2], an.knots[2][2]);
        const double d = 14.0 - (g - c).length();
        return std::min(std::max(0.3 * d, 0.0), 0.9);
    });
    const render::Camera cam(lookAtCamera(40, 32, Vec3d(40, 70, 120), c));
    for (render::Shading sh : {render::Shading::Scatter, render::Shading::Emission, render::Shading::Surface}) {
        render::RenderSettings rs;
        rs.shading = sh;
        render::RenderStats s1, s2;
        const render::Image a = render::Renderer(m, rs, false).render(cam, &s1, false);
        rs.cellBounds = false;
        const render::Image b = render::Renderer(m, rs, false).render(cam, &s2, false);
        ASSERT_EQ(a.rgba.size(), b.rgba.size());
        EXPECT_EQ(std::memcmp(a.rgba.data(), b.rgba.data(), a.rgba.size() * sizeof(float)), 0)
            << render::shadingName(sh);
        EXPECT_EQ(std::memcmp(a.depth.data(), b.depth.data(), a.depth.size() * sizeof(float)), 0)
            << render::shadingName(sh);
        double alpha = 0;
        for (size_t i = 3; i < a.rgba.size(); i += 4) alpha = std::max(alpha, double(a.rgba[i]));
        EXPECT_GT(alpha, 0.5) << render::shadingName(sh);
        EXPECT_EQ(s2.boundSkips, 0u);
        EXPECT_GT(s1.boundSkips, s1.samples / 20) << render::shadingName(sh);
        EXPECT_EQ(s1.samples, s2.samples);
        EXPECT_LT(s1.evaluations + s1.boundSkips / 2, s2.evaluations) << render::shadingName(sh);
    }
}

TEST(TestRender, NewtonDepthMatchesAnalyticSphere)
{
    // O(x) = 0.5 - 0.5 |x - c|^2 / 15^2: the iso-surface O = s is a sphere of radius
    // 15 sqrt(1 - 2 s), exactly reproduced by the spline (quadratic, no T-junctions).
    const Vec3d c(32.3, 31.6, 32.8);
    const double s = 0.05, Rs = 15.0 * std::sqrt(1.0 - 2.0 * s);
    TSplineVolume m = makeModel(64, 8, [&](const lattice::Anchor& an) {
        return quadraticBlossom(an, 0.5, Vec3d(-0.5 / 225.0), c);
    });
    render::RenderSettings rs;
    rs.threshold = s;
    rs.step = 2.0; // coarse steps: the boundary comes from Newton, not from the samples
    render::CameraSettings cs = lookAtCamera(64, 64, Vec3d(82, 57, 72), c);
    const render::Camera cam(cs);
    render::RenderStats st;
    const render::Image img = render::Renderer(m, rs, false).render(cam, &st, false);
    size_t hits = 0, good = 0, analyticHits = 0;
    for (int y = 0; y < 64; ++y)
        for (int x = 0; x < 64; ++x) {
            const render::WorldRay r = cam.ray(x, y);
            // |e + t d - c|^2 = Rs^2
            const Vec3d oc = r.eye - c;
            const double b = oc.dot(r.dir), disc = b * b - (oc.lengthSqr() - Rs * Rs);
            const double z = img.depth[size_t(y) * 64 + size_t(x)];
            if (disc <= 0.0) {
                EXPECT_TRUE(std::isinf(z) || disc > -1e-3) << x << "," << y;
                continue;
            }
            ++analyticHits;
            if (std::isinf(z)) continue;
            ++hits;
            if (std::abs(z - (-b - std::sqrt(disc))) <= 1e-3) ++good;
        }
    EXPECT_GT(analyticHits, 600u);
    EXPECT_GE(double(hits), 0.99 * double(analyticHits));
    EXPECT_GE(double(good), 0.99 * double(hits)) << good << " of " << hits;
    EXPECT_GT(st.newtonSolves, 0u);

    // Exits (crossings after the first) take the looser later tolerance: Z is untouched, the
    // pixels barely move, and they cost fewer iterations than at the first's tolerance.
    rs.newtonLaterTolerance = rs.newtonTolerance;
    render::RenderStats tight;
    const render::Image ref = render::Renderer(m, rs, false).render(cam, &tight, false);
    EXPECT_EQ(tight.newtonSolves, st.newtonSolves);
    EXPECT_GT(st.newtonSolves, size_t(analyticHits)) << "rays must leave the sphere too";
    EXPECT_LT(st.newtonIterations, tight.newtonIterations);
    ASSERT_EQ(std::memcmp(ref.depth.data(), img.depth.data(), img.depth.size() * sizeof(float)), 0);
    for (size_t i = 0; i < img.rgba.size(); ++i) EXPECT_NEAR(img.rgba[i], ref.rgba[i], 1e-5);
}

TEST(TestRender, ThreadsAndCropsGiveIdenticalPixels)
{
    const Vec3d c(32, 32, 32);
    TSplineVolume m = makeModel(
        64, 4, [&](const lattice::Anchor& an) { return quadraticBlossom(an, 0.2, Vec3d(-0.2 / 400.0), c); },
        [&](const Vec3d& g) { return Vec3d(g[0] / 64.0, 0.3, g[2] / 64.0); });
    render::RenderSettings rs;
    render::CameraSettings cs = lookAtCamera(50, 38, Vec3d(-22, 68, 88), c);
    const render::Camera cam(cs);
    const render::Image serial = render::Renderer(m, rs, false).render(cam, nullptr, false);
    const render::Image threaded = render::Renderer(m, rs, true).render(cam, nullptr, true);
    ASSERT_EQ(serial.rgba.size(), threaded.rgba.size());
    EXPECT_EQ(0, std::memcmp(serial.rgba.data(), threaded.rgba.data(), serial.rgba.size() * 4));
    EXPECT_EQ(0, std::memcmp(serial.depth.data(), threaded.depth.data(), serial.depth.size() * 4));
    // Four crop tiles assembled = the full frame.
    const int xs[3] = {0, 21, 50}, ys[3] = {0, 17, 38};
    for (int ty = 0; ty < 2; ++ty)
        for (int tx = 0; tx < 2; ++tx) {
            rs.window = {xs[tx], xs[tx + 1] - 1, ys[ty], ys[ty + 1] - 1};
            const render::Image t = render::Renderer(m, rs, true).render(cam, nullptr, true);
            for (int y = rs.window.y0; y <= rs.window.y1; ++y)
                for (int x = rs.window.x0; x <= rs.window.x1; ++x)
                    for (int k = 0; k < 4; ++k)
                        ASSERT_EQ(t.rgba[(size_t(y - rs.window.y0) * size_t(t.width()) + size_t(x - rs.window.x0)) * 4 + size_t(k)],
                                  serial.rgba[(size_t(y) * 50 + size_t(x)) * 4 + size_t(k)]);
        }
}

TEST(TestRender, ShadowGridMatchesMarchedShadowRays)
{
    // A smooth ball (density 1 - r^2 / R^2): tau(x) against a fine march of the same integral.
    render::ShadowSettings ss;
    ss.lightDir = Vec3d(0.3, 0.5, -0.2);
    ss.gain = 0.2;
    ss.offset = 3.0;
    ss.spacing = 1.0;
    const double R = 20.0;
    auto ball = [&](const Vec3d* p, size_t n, double* o) {
        for (size_t i = 0; i < n; ++i) o[i] = std::max(0.0, 1.0 - p[i].lengthSqr() / (R * R));
    };
    render::ShadowGrid g(render::Box{Vec3d(-26), Vec3d(26)}, ss, ball, true);
    EXPECT_LT(g.kernelError(), 3e-3);
    const Vec3d L = ss.lightDir.unit();
    std::mt19937_64 rng(3);
    std::uniform_real_distribution<double> u(-15, 15);
    for (int i = 0; i < 50; ++i) {
        const Vec3d p(u(rng), u(rng), u(rng));
        double ref = 0;
        for (double t = ss.offset + 0.0025; t < 100; t += 0.005)
            ref += 0.005 * std::max(0.0, 1.0 - (p + L * t).lengthSqr() / (R * R)) / (1 + ss.gain * t);
        EXPECT_NEAR(g.opticalDepth(p), ref, 0.02 * ref + 0.05) << p;
    }
}

TEST(TestRender, LazyShadowGridIsBitIdenticalInAnyOrder)
{
    // A ball with a sharp shell and a smooth core; lookups in the half away from the light.
    render::ShadowSettings ss;
    ss.lightDir = Vec3d(0.3, 0.5, -0.2);
    ss.spacing = 1.5;
    auto ball = [](const Vec3d* p, size_t n, double* o) {
        for (size_t i = 0; i < n; ++i) {
            const double r = p[i].length();
            o[i] = r < 15 ? 0.5 + 0.02 * p[i][0] : (r < 18 ? 1.0 : 0.0);
        }
    };
    const render::Box box{Vec3d(-20), Vec3d(20)};
    const render::ShadowGrid eager(box, ss, ball, true);
    EXPECT_EQ(eager.evaluatedPointCount(), eager.pointCount());
    ss.lazy = true;
    const render::ShadowGrid lazy1(box, ss, ball), lazy2(box, ss, ball);
    EXPECT_EQ(lazy1.evaluatedPointCount(), 0u);
    const Vec3d L = ss.lightDir.unit();
    std::mt19937_64 rng(8);
    std::uniform_real_distribution<double> u(-19, 19);
    std::vector<Vec3d> pts;
    while (pts.size() < 4000) {
        const Vec3d p(u(rng), u(rng), u(rng));
        if (p.dot(L) < 0) pts.push_back(p);
    }
    std::vector<double> t1(pts.size()), t2(pts.size());
    tbb::parallel_for(size_t(0), pts.size(), [&](size_t i) { t1[i] = lazy1.opticalDepth(pts[i]); });
    for (size_t i = pts.size(); i-- > 0;) t2[i] = lazy2.opticalDepth(pts[i]);
    size_t nonzero = 0;
    for (size_t i = 0; i < pts.size(); ++i) {
        const double e = eager.opticalDepth(pts[i]);
        ASSERT_EQ(std::memcmp(&t1[i], &e, sizeof(double)), 0) << pts[i];
        ASSERT_EQ(std::memcmp(&t2[i], &e, sizeof(double)), 0) << pts[i];
        nonzero += e > 0 ? 1 : 0;
    }
    EXPECT_GT(nonzero, pts.size() / 2);
    // Only the columns' parts between the light and the lookups were evaluated, the same
    // amount in either order.
    EXPECT_EQ(lazy1.evaluatedPointCount(), lazy2.evaluatedPointCount());
    EXPECT_LT(lazy1.evaluatedPointCount(), eager.pointCount() * 3 / 4);
    EXPECT_GT(lazy1.evaluatedPointCount(), 0u);
}

TEST(TestRender, ShadowKernelFit)
{
    std::vector<double> a, lambda;
    double err = 1;
    render::fitShadowKernel(0.2, 500.0, 8, a, lambda, &err);
    EXPECT_LT(err, 3e-3);
    for (double s : {0.0, 1.0, 7.0, 60.0, 400.0}) {
        double w = 0;
        for (size_t j = 0; j < a.size(); ++j) w += a[j] * std::exp(-lambda[j] * s);
        EXPECT_NEAR(w, 1.0 / (1.0 + 0.2 * s), 3e-3) << s;
    }
    render::fitShadowKernel(0.0, 500.0, 8, a, lambda, &err); // gain 0: w = 1 exactly
    ASSERT_EQ(a.size(), 1u);
    EXPECT_EQ(a[0], 1.0);
    EXPECT_EQ(lambda[0], 0.0);
}

TEST(TestRender, BlockSceneIntervalsMatchBruteForce)
{
    std::mt19937_64 rng(11);
    std::vector<render::Box> boxes;
    std::uniform_int_distribution<int> bi(0, 7);
    std::set<std::array<int, 3>> used;
    while (boxes.size() < 60) {
        const std::array<int, 3> b{bi(rng), bi(rng), bi(rng)};
        if (!used.insert(b).second) continue;
        const Vec3d lo(8.0 * b[0] - 0.5, 8.0 * b[1] - 0.5, 8.0 * b[2] - 0.5);
        boxes.push_back({lo, lo + Vec3d(8.0)});
    }
    render::BlockScene scene(boxes);
    std::uniform_real_distribution<double> u(-20, 80), d(-1, 1);
    std::vector<render::Interval> iv;
    for (int r = 0; r < 500; ++r) {
        const Vec3d o(u(rng), u(rng), u(rng));
        Vec3d dir(d(rng), d(rng), d(rng));
        dir.normalize();
        scene.intervals(o, dir, 0.0, 1e9, iv);
        // Brute force: is t inside some box? sample along the ray.
        for (double t = 0.05; t < 200; t += 0.1) {
            const Vec3d p = o + dir * t;
            bool inBox = false;
            for (const auto& b : boxes)
                inBox = inBox || (p[0] > b.lo[0] + 1e-9 && p[0] < b.hi[0] - 1e-9 && p[1] > b.lo[1] + 1e-9 &&
                                  p[1] < b.hi[1] - 1e-9 && p[2] > b.lo[2] + 1e-9 && p[2] < b.hi[2] - 1e-9);
            bool inIv = false;
            for (const auto& i : iv) inIv = inIv || (t >= i.t0 && t <= i.t1);
            if (inBox) ASSERT_TRUE(inIv) << "ray " << r << " t " << t;
        }
        for (size_t i = 1; i < iv.size(); ++i) EXPECT_GT(iv[i].t0, iv[i - 1].t1); // sorted, disjoint
    }
}

TEST(TestRender, ValueBoundsContainTheField)
{
    const Vec3d c(10, 12, 9);
    TSplineVolume m = makeModel(32, 4, [&](const lattice::Anchor& an) {
        return quadraticBlossom(an, 1.0, Vec3d(-0.01, 0.02, -0.005), c);
    });
    const model::BezierField& f = m.attribute(0).field();
    std::mt19937_64 rng(5);
    std::uniform_real_distribution<double> u(0, 24);
    for (int i = 0; i < 30; ++i) {
        const Vec3d lo(u(rng), u(rng), u(rng)), hi = lo + Vec3d(8);
        double vmin, vmax;
        ASSERT_TRUE(f.valueBounds(lo, hi, &vmin, &vmax));
        for (int k = 0; k < 200; ++k) {
            const Vec3d p(lo[0] + 8 * std::generate_canonical<double, 53>(rng), lo[1] + 8 * std::generate_canonical<double, 53>(rng),
                          lo[2] + 8 * std::generate_canonical<double, 53>(rng));
            model::EvalResult r;
            ASSERT_TRUE(f.eval(p, 0, r));
            EXPECT_GE(r.value[0], vmin - 1e-6);
            EXPECT_LE(r.value[0], vmax + 1e-6);
        }
    }
    double a, b;
    EXPECT_FALSE(f.valueBounds(Vec3d(40), Vec3d(50), &a, &b));
}

TEST(TestRender, TransferFunctionParsesAndInterpolates)
{
    const auto tf = render::TransferFunction::parse("0:0,0,0,0;1:1,0.5,0,0.8");
    const auto mid = tf(0.5);
    EXPECT_DOUBLE_EQ(mid[0], 0.5);
    EXPECT_DOUBLE_EQ(mid[1], 0.25);
    EXPECT_DOUBLE_EQ(mid[3], 0.4);
    double dop = 0;
    tf(0.25, &dop);
    EXPECT_DOUBLE_EQ(dop, 0.8);
    EXPECT_DOUBLE_EQ(tf(-3)[3], 0.0); // clamped
    EXPECT_DOUBLE_EQ(tf(7)[3], 0.8);
    EXPECT_DOUBLE_EQ(tf.maxOpacity(0.2, 0.6), 0.8 * 0.6);
    const auto ramp = render::TransferFunction::parse("ramp:2:4");
    EXPECT_DOUBLE_EQ(ramp(3)[3], 0.5);
    for (const char* bad : {"", "0:1,1,1", "1:0,0,0,0;0:1,1,1,1", "0:0,0,0,2", "x:0,0,0,0", "ramp:3:1"})
        EXPECT_THROW(render::TransferFunction::parse(bad), ValueError) << bad;
}

TEST(TestRender, CameraRaysAreOpenVdbsBitForBit)
{
    // The reference: OpenVDB's own cameras (what vdb_render uses), on a Film of the raster.
    std::mt19937 rng(7);
    std::uniform_real_distribution<double> u(-1.0, 1.0);
    int cases = 0;
    for (int t = 0; t < 24; ++t) {
        render::CameraSettings cs;
        cs.perspective = t % 3 != 2;
        cs.width = 1 + int(rng() % 97);
        cs.height = 1 + int(rng() % 61);
        cs.focal = 20.0 + 60.0 * (0.5 + 0.5 * u(rng));
        cs.aperture = 41.2136 * (1.0 + 0.3 * u(rng));
        cs.frame = 2.0 + u(rng);
        cs.znear = 1e-3 * (2.0 + u(rng));
        cs.zfar = t % 2 ? 1e4 : double(std::numeric_limits<float>::max());
        cs.rotate = Vec3d(180 * u(rng), 180 * u(rng), 180 * u(rng));
        cs.translate = Vec3d(10 * u(rng), 10 * u(rng), 10 * u(rng));
        cs.lookat = t % 4 == 1;
        cs.target = Vec3d(u(rng), u(rng), u(rng));
        cs.up = Vec3d(0.1 * u(rng), 1.0, 0.1 * u(rng));
        openvdb::tools::Film film(size_t(cs.width), size_t(cs.height));
        std::unique_ptr<openvdb::tools::BaseCamera> ref;
        if (cs.perspective)
            ref.reset(new openvdb::tools::PerspectiveCamera(film, cs.rotate, cs.translate, cs.focal, cs.aperture,
                                                            cs.znear, cs.zfar));
        else
            ref.reset(new openvdb::tools::OrthographicCamera(film, cs.rotate, cs.translate, cs.frame, cs.znear,
                                                             cs.zfar));
        if (cs.lookat) ref->lookAt(cs.target, cs.up);
        const render::Camera cam(cs);
        for (int k = 0; k < 40; ++k) {
            const int i = int(rng() % unsigned(cs.width)), j = int(rng() % unsigned(cs.height));
            const double di = k == 0 ? 0.5 : 0.5 + 0.5 * u(rng), dj = k == 0 ? 0.5 : 0.5 + 0.5 * u(rng);
            const openvdb::math::Ray<double> r = ref->getRay(size_t(i), size_t(j), di, dj);
            const render::WorldRay w = cam.ray(i, j, di, dj);
            for (int a = 0; a < 3; ++a) {
                ASSERT_EQ(w.eye[a], r.eye()[a]) << "case " << t << " pixel " << i << "," << j;
                ASSERT_EQ(w.dir[a], r.dir()[a]) << "case " << t << " pixel " << i << "," << j;
            }
            ASSERT_EQ(w.t0, r.t0());
            ASSERT_EQ(w.t1, r.t1());
            ++cases;
        }
    }
    EXPECT_EQ(cases, 24 * 40);
}

TEST(TestRender, CameraMatchesVdbRenderConventions)
{
    render::CameraSettings cs;
    cs.width = 200;
    cs.height = 100;
    cs.translate = Vec3d(1, 2, 3);
    const render::Camera cam(cs);
    const render::WorldRay c = cam.centreRay();
    EXPECT_NEAR((c.eye - Vec3d(1, 2, 3)).length(), 0.0, 1e-12);
    EXPECT_NEAR((c.dir - Vec3d(0, 0, -1)).length(), 0.0, 1e-12); // no rotation: looks down -z
    // Horizontal field of view from focal 50 and aperture 41.2136: about 44.7 degrees.
    const render::WorldRay l = cam.ray(0, 50, 0.0, 0.0), r = cam.ray(199, 50, 1.0, 0.0);
    const double fov = std::acos(l.dir.dot(r.dir)) * 180.0 / M_PI;
    EXPECT_NEAR(fov, render::CameraSettings::focalToFov(50, 41.2136), 1e-6);
    EXPECT_LT(l.dir[0], 0.0); // column 0 is on the left
    EXPECT_GT(cam.ray(100, 0).dir[1], 0.0); // row 0 is the top
    cs.width = 0;
    EXPECT_THROW(render::Camera{cs}, ValueError);
}
