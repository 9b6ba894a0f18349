// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/render/Renderer.h>

#include <tsvdb/model/BrickField.h>

#include <tsvdb/Exception.h>
#include <tsvdb/render/BlockScene.h>
#include <tsvdb/render/ShadowGrid.h>
#include <tsvdb/util/Parallel.h>

#include <openvdb/openvdb.h>

#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <mutex>
#include <sstream>

namespace tsvdb {
namespace render {

using model::Attribute;
using model::AttributeType;
using model::EvalResult;

const char* shadingName(Shading s)
{
    switch (s) {
    case Shading::Auto: return "auto";
    case Shading::Emission: return "emission";
    case Shading::Transfer: return "transfer";
    case Shading::Scatter: return "scatter";
    case Shading::Surface: return "surface";
    }
    return "?";
}

std::string RenderSettings::validate() const
{
    std::ostringstream os;
    auto nonneg = [](const Vec3d& v) { return v[0] >= 0 && v[1] >= 0 && v[2] >= 0; };
    if (!(step > 0.0) || !std::isfinite(step)) os << "expected a positive step, got " << step;
    else if (!(shadowStep > 0.0) || !std::isfinite(shadowStep)) os << "expected a positive shadow step, got " << shadowStep;
    else if (!(shadowGrid > 0.0) || !std::isfinite(shadowGrid)) os << "expected a positive shadow grid spacing, got " << shadowGrid;
    else if (!nonneg(absorb) || !nonneg(scatter)) os << "absorption and scattering must be non-negative";
    else if (!((scatter + absorb)[0] > 0 && (scatter + absorb)[1] > 0 && (scatter + absorb)[2] > 0))
        os << "absorption + scattering must be positive in every channel";
    else if (!(lightDir.lengthSqr() > 0.0)) os << "the light direction must be non-zero";
    else if (!nonneg(lightColor)) os << "the light colour must be non-negative";
    else if (!(gain >= 0.0)) os << "expected gain >= 0, got " << gain;
    else if (!(cutoff >= 0.0 && cutoff < 1.0)) os << "expected 0 <= cutoff < 1, got " << cutoff;
    else if (!(threshold >= 0.0 && threshold < 1.0)) os << "expected 0 <= threshold < 1, got " << threshold;
    else if (!(opacityScale > 0.0)) os << "expected a positive opacity scale, got " << opacityScale;
    else if (!(newtonTolerance > 0.0) || !(newtonLaterTolerance > 0.0) || newtonMaxIterations < 1)
        os << "bad Newton settings";
    else if (skipBoxSize != 1 && skipBoxSize != 2 && skipBoxSize != 4 && skipBoxSize != 8)
        os << "expected a skip box size of 1, 2, 4 or 8 voxels, got " << skipBoxSize;
    else if (shading == Shading::Transfer && transfer.empty()) os << "transfer shading needs a transfer function";
    else if (labels && palette.empty()) os << "a label grid needs a palette";
    else if (std::isinf(isovalue)) os << "expected a finite isovalue, got " << isovalue;
    return os.str();
}

namespace {

using ErrorAccessor = openvdb::tree::ValueAccessor<const openvdb::FloatTree>;

int findNamed(const model::TSplineVolume& m, AttributeType type, std::initializer_list<const char*> names)
{
    for (const char* n : names) {
        const int64_t i = m.findAttribute(n);
        if (i >= 0 && m.attribute(size_t(i)).type() == type) return int(i);
    }
    for (size_t i = 0; i < m.attributeCount(); ++i)
        if (m.attribute(i).type() == type) return int(i);
    return -1;
}

int namedOfType(const model::TSplineVolume& m, const std::string& name, AttributeType type, const char* role)
{
    const size_t i = m.attributeIndex(name); // throws LookupError listing the attributes
    if (m.attribute(i).type() != type)
        throw ValueError(std::string(role) + " attribute '" + name + "' is " +
                         model::typeName(m.attribute(i).type()) + ", expected " + model::typeName(type));
    return int(i);
}

/// Deterministic per-pixel jitter in [0, 1) (a 32-bit integer hash of the pixel).
double pixelJitter(int x, int y)
{
    uint32_t h = uint32_t(x) * 0x8da6b343u ^ uint32_t(y) * 0xd8163841u;
    h ^= h >> 16;
    h *= 0x7feb352du;
    h ^= h >> 15;
    h *= 0x846ca68bu;
    h ^= h >> 16;
    return double(h >> 8) * (1.0 / 16777216.0);
}

/// One node of the quadrature along a ray.
struct Node {
    double t = 0.0;
    double o = 0.0;      ///< boundary field
    bool medium = false; ///< o >= threshold
    /// false: not evaluated, o is only a bound (below the threshold; see node()).
    bool known = true;
    double kappa[3] = {0, 0, 0};
    double emit[3] = {0, 0, 0};
};

/// Per-task statistics.
struct Counters {
    uint64_t samples = 0, evaluations = 0, newtonSolves = 0, newtonIterations = 0, newtonFailures = 0;
    uint64_t boundSkips = 0; ///< samples not evaluated: their cell's bound is below the threshold
    /// Evaluation output reused sample after sample (a fresh EvalResult zero-fills its 30
    /// doubles each time; not measurable on its own against this machine's noise).
    EvalResult result;
};

} // namespace

AttributeChoice pickAttributes(const model::TSplineVolume& m, const RenderSettings& s)
{
    AttributeChoice c;
    c.shading = s.shading;
    if (c.shading == Shading::Auto) {
        if (!s.transfer.empty()) c.shading = Shading::Transfer;
        else if (!s.color.empty() || (findNamed(m, AttributeType::Vec3, {}) >= 0 &&
                                      findNamed(m, AttributeType::Float, {}) >= 0))
            c.shading = Shading::Emission;
        else c.shading = Shading::Scatter;
    }
    if (!s.attribute.empty()) c.scalar = namedOfType(m, s.attribute, AttributeType::Float, "the scalar");
    else c.scalar = findNamed(m, AttributeType::Float, {"opacity", "density", "alpha", "Alpha", "A"});
    if (c.scalar < 0) throw LookupError("the model has no scalar (Float) attribute to render");
    if (c.shading == Shading::Emission) {
        if (!s.color.empty()) c.color = namedOfType(m, s.color, AttributeType::Vec3, "the colour");
        else c.color = findNamed(m, AttributeType::Vec3, {"Cd", "color", "colour", "rgb"});
        if (c.color < 0) throw LookupError("emission shading needs a colour (Vec3) attribute; the model has none");
    }
    if (c.shading == Shading::Surface) { // a colour is optional
        if (!s.color.empty()) c.color = namedOfType(m, s.color, AttributeType::Vec3, "the colour");
        else c.color = findNamed(m, AttributeType::Vec3, {"Cd", "color", "colour", "rgb"});
    }
    if (c.shading == Shading::Transfer && s.transfer.empty())
        throw ValueError("transfer shading needs a transfer function");
    return c;
}

struct Renderer::Impl {
    const model::TSplineVolume& model;
    RenderSettings s;
    AttributeChoice choice;
    const Attribute* scalar = nullptr;
    const Attribute* color = nullptr;
    /// The attributes rendered, in the form evaluated along rays (see model/BrickField.h): the
    /// attributes' own bricks (a model read with Extraction::Bricks), else built here.
    const model::BrickField* scalarField = nullptr;
    const model::BrickField* colorField = nullptr;
    model::BrickField ownScalar, ownColor;
    /// A model of materials: per material the parts' fields (scalarField and colorField are
    /// material 1's); a sample evaluates the part of its nearest voxel's material.
    std::vector<const model::BrickField*> scalarParts, colorParts;
    std::vector<std::unique_ptr<model::BrickField>> ownParts;
    const model::BrickField* scalarFieldAt(const Vec3d& p) const
    {
        if (scalarParts.empty()) return scalarField;
        const int l = model.activeBlocks().labelAt(openvdb::Coord::round(p));
        return scalarParts[l > 0 ? size_t(l - 1) : 0];
    }
    const model::BrickField* colorFieldAt(const Vec3d& p) const
    {
        if (colorParts.empty()) return colorField;
        const int l = model.activeBlocks().labelAt(openvdb::Coord::round(p));
        return colorParts[l > 0 ? size_t(l - 1) : 0];
    }
    std::unique_ptr<BlockScene> scene;
    Box domainBox;
    std::unique_ptr<ShadowGrid> shadow;
    openvdb::FloatTree::Ptr errorTree; // block coordinate -> mean error (adaptive sampling)
    int log2Block = 3;
    double boundaryThreshold = 0.0;
    /// Samples bounded below the threshold by their cell are not evaluated (node()): with
    /// skipping (samples inside active blocks), where the boundary field grows with the value.
    bool boundSkip = false;
    double valueThreshold = 0.0; ///< the scalar value where the boundary field reaches its threshold
    /// Surface: the boundary field is surfSign (v - iso), non-negative inside.
    double iso = 0.0, surfSign = 1.0;
    Vec3d ext{1.0}, albedo{1.0};
    uint64_t blocks = 0, visibleBlocks = 0;
    /// Whether the model has a voxel mask: samples in visible boxes may still fall on
    /// inactive voxels of a partial block, so they test it.
    bool voxelMasked = false;
    size_t shadowPoints = 0;
    double setupSeconds = 0.0;

    Impl(const model::TSplineVolume& m, const RenderSettings& st) : model(m), s(st) {}

    /// Scalar value at index point p (order 0 or 1); the background outside the model.
    void scalarAt(const Vec3d& p, int order, EvalResult& r, Counters& c) const
    {
        ++c.evaluations;
        // With skipping, samples lie in visible boxes, inside active blocks (and, with a voxel
        // mask, they test it); without it, the background outside them, as the model's masked
        // evaluation gives.
        if (!(((s.skip && !voxelMasked) || model.isActiveAt(p)) && scalarFieldAt(p)->eval(p, order, r))) {
            r = EvalResult();
            r.value[0] = scalar->background()[0];
        }
    }

    /// The colour at @a p (the background outside the active blocks when not skipping).
    bool colorAt(const Vec3d& p, EvalResult& col) const
    {
        return ((s.skip && !voxelMasked) || model.isActiveAt(p)) && colorFieldAt(p)->eval(p, 0, col);
    }

    /// Boundary field from the scalar value (and its derivative with respect to the value).
    double boundary(double v, double* dv = nullptr) const
    {
        if (choice.shading == Shading::Transfer) return s.transfer(v, dv)[3];
        if (choice.shading == Shading::Surface) {
            if (dv) *dv = surfSign;
            return surfSign * (v - iso);
        }
        if (dv) *dv = 1.0;
        return v;
    }

    static double opacityToKappa(double o)
    {
        return -std::log1p(-std::min(std::max(o, 0.0), 1.0 - 1e-7));
    }

    /// Label colour at index point p: false where unlabelled (not rendered).
    bool labelColour(const Vec3d& p, Vec3d& rgb) const
    {
        const Vec3d li = s.labels->transform().worldToIndex(model.indexToWorld(p));
        const int32_t l = s.labels->tree().getValue(openvdb::Coord::round(li));
        if (l <= 0) return false;
        rgb = s.palette[size_t(l - 1) % s.palette.size()];
        return true;
    }

    /// Fill the medium part of a node at index point p with scalar value v.
    void shade(const Vec3d& p, double v, Node& n, Counters& c) const
    {
        if (s.labels) {
            Vec3d rgb;
            if (!labelColour(p, rgb)) {
                for (int ch = 0; ch < 3; ++ch) n.kappa[ch] = n.emit[ch] = 0.0;
                return;
            }
            shadeMaterial(p, v, n, c);
            for (int ch = 0; ch < 3; ++ch)
                n.emit[ch] = choice.shading == Shading::Scatter ? n.emit[ch] * rgb[ch] : rgb[ch];
            return;
        }
        shadeMaterial(p, v, n, c);
    }

    void shadeMaterial(const Vec3d& p, double v, Node& n, Counters& c) const
    {
        switch (choice.shading) {
        case Shading::Emission: {
            const double k = opacityToKappa(v) * s.opacityScale;
            EvalResult col;
            ++c.evaluations;
            if (!colorAt(p, col))
                for (int ch = 0; ch < 3; ++ch) col.value[ch] = color->background()[size_t(ch)];
            for (int ch = 0; ch < 3; ++ch) {
                n.kappa[ch] = k;
                n.emit[ch] = std::max(0.0, col.value[ch]);
            }
            break;
        }
        case Shading::Transfer: {
            const TransferFunction::RGBA rgba = s.transfer(v);
            const double k = opacityToKappa(rgba[3]) * s.opacityScale;
            for (int ch = 0; ch < 3; ++ch) {
                n.kappa[ch] = k;
                n.emit[ch] = rgba[size_t(ch)];
            }
            break;
        }
        case Shading::Surface: break; // shaded once, at the hit (surfaceHit)
        case Shading::Scatter:
        default: {
            const double d = std::max(v, 0.0);
            const double tau = shadow && d > 0.0 ? shadow->opticalDepth(p) : 0.0; // no light without density
            const bool grey = ext[0] == ext[1] && ext[1] == ext[2]; // one exponential for the three
            const double e0 = std::exp(-ext[0] * tau);
            for (int ch = 0; ch < 3; ++ch) {
                n.kappa[ch] = ext[ch] * d;
                n.emit[ch] = albedo[ch] * (grey ? e0 : std::exp(-ext[ch] * tau));
            }
            break;
        }
        }
    }

    Node node(const Vec3d& org, const Vec3d& dir, double t, Counters& c, bool bounded = true) const
    {
        Node n;
        n.t = t;
        const Vec3d p = org + dir * t;
        EvalResult& r = c.result;
        if (bounded && boundSkip) {
            // A sample whose cell bounds the scalar below the threshold is outside the medium,
            // whatever its value: it is not evaluated unless a crossing needs its value.
            bool below = false;
            if ((voxelMasked && !model.isActiveAt(p)) || !scalarFieldAt(p)->evalBelow(p, valueThreshold, r, below)) {
                r = EvalResult(); // a masked voxel, or outside the field: the background
                r.value[0] = scalar->background()[0];
            }
            if (below) {
                ++c.boundSkips;
                n.o = boundary(r.value[0]);
                n.known = false;
                return n;
            }
            ++c.evaluations;
        } else {
            scalarAt(p, 0, r, c);
        }
        n.o = boundary(r.value[0]);
        n.medium = n.o >= boundaryThreshold;
        if (n.medium) shade(p, r.value[0], n, c);
        return n;
    }

    /// The crossing of the boundary field through the threshold between nodes a and b (one
    /// in the medium, one not): Newton on o(t) - s with d o/dt = grad o . dir, kept inside
    /// the shrinking bracket by bisection steps.
    Node crossing(const Vec3d& org, const Vec3d& dir, const Node& a0, const Node& b0, double tol, Counters& c) const
    {
        // The end outside the medium may have been bounded, not evaluated: its value starts
        // the secant step.
        const Node a = a0.known ? a0 : node(org, dir, a0.t, c, false);
        const Node b = b0.known ? b0 : node(org, dir, b0.t, c, false);
        ++c.newtonSolves;
        const double s0 = boundaryThreshold;
        double lo = a.t, hi = b.t;
        const bool loInside = a.medium; // sign of (o - s) at lo: inside = non-negative
        double flo = a.o - s0, fhi = b.o - s0;
        double t = (std::abs(fhi - flo) > 0.0) ? lo + (hi - lo) * (-flo) / (fhi - flo) : 0.5 * (lo + hi);
        if (!(t > lo && t < hi)) t = 0.5 * (lo + hi);
        bool converged = false;
        double vLast = 0.0; // scalar value at the last iterate
        for (int it = 0; it < s.newtonMaxIterations; ++it) {
            ++c.newtonIterations;
            EvalResult& r = c.result;
            const Vec3d p = org + dir * t;
            scalarAt(p, 1, r, c);
            vLast = r.value[0];
            double dodv = 1.0;
            const double f = boundary(r.value[0], &dodv) - s0;
            const double df = dodv * (r.grad[0][0] * dir[0] + r.grad[0][1] * dir[1] + r.grad[0][2] * dir[2]);
            if ((f >= 0.0) == loInside) {
                lo = t;
                flo = f;
            } else {
                hi = t;
                fhi = f;
            }
            double tn = (df != 0.0 && std::isfinite(df)) ? t - f / df : lo - 1.0;
            if (!(tn > lo && tn < hi)) {
                // Newton left the bracket: a secant step inside it (regula falsi), else bisect.
                tn = (fhi != flo) ? lo + (hi - lo) * (-flo) / (fhi - flo) : 0.5 * (lo + hi);
                if (!(tn > lo && tn < hi)) tn = 0.5 * (lo + hi);
            }
            const double moved = std::abs(tn - t);
            t = tn;
            if (moved < tol || hi - lo < tol) {
                converged = true;
                break;
            }
        }
        if (!converged) ++c.newtonFailures; // give up: the last iterate, still bracketed
        Node n;
        n.t = t;
        n.o = s0;
        n.medium = true;
        // The boundary field equals s0 here: for opacity / density shading that is the value;
        // a transfer function's input is the last iterate's (within the tolerance).
        const double v = choice.shading == Shading::Transfer ? vLast : s0;
        shade(org + dir * t, v, n, c);
        return n;
    }

    double stepAt(const Vec3d& p, ErrorAccessor* acc, double d1, double d2) const
    {
        if (!acc) return s.step;
        const openvdb::Coord v = openvdb::Coord::round(p);
        const openvdb::Coord b(v[0] >> log2Block, v[1] >> log2Block, v[2] >> log2Block);
        const double e = acc->getValue(b);
        if (e < d1) return s.step;
        if (e < d2) return s.step / 5.0;
        return s.step / 10.0;
    }

    struct PixelResult {
        double rgb[3] = {0, 0, 0};
        double T[3] = {1, 1, 1};
        double depth = std::numeric_limits<double>::infinity();
        double normal[3] = {0, 0, 0};
        uint64_t samples = 0;
    };

    /// Surface shading at the hit at index point p, seen along world direction wdir: the
    /// exact gradient gives the normal; the pixel becomes opaque.
    void surfaceHit(const Vec3d& p, const Vec3d& wdir, PixelResult& px, Counters& c) const
    {
        EvalResult& r = c.result;
        scalarAt(p, 1, r, c);
        model.derivativesToWorld(1, 1, r);
        Vec3d n(-surfSign * r.grad[0][0], -surfSign * r.grad[0][1], -surfSign * r.grad[0][2]); // outward
        const double gl = n.length();
        n = gl > 0.0 ? n / gl : -wdir;
        if (n.dot(wdir) > 0.0) n = -n; // two-sided: the side the camera sees
        Vec3d rgb(1.0);
        if (color) {
            EvalResult col;
            ++c.evaluations;
            if (colorAt(p, col))
                for (int ch = 0; ch < 3; ++ch) rgb[ch] = std::max(0.0, col.value[ch]);
            else
                for (int ch = 0; ch < 3; ++ch) rgb[ch] = color->background()[size_t(ch)];
        }
        const double head = 0.3 * std::abs(n.dot(wdir));
        const double lit = std::max(0.0, n.dot(s.lightDir.unitSafe()));
        for (int ch = 0; ch < 3; ++ch) {
            px.rgb[ch] = rgb[ch] * (head + s.lightColor[ch] * lit);
            px.T[ch] = 0.0;
            px.normal[ch] = n[ch];
        }
    }

    bool terminated(const double T[3]) const
    {
        if (choice.shading == Shading::Scatter) // vdb_render's rule
            return T[0] * T[0] + T[1] * T[1] + T[2] * T[2] < s.cutoff;
        return (T[0] + T[1] + T[2]) / 3.0 < 1e-3;
    }

    /// Composite the medium part of segment [a, b] (nodes already refined: both medium, or
    /// neither).
    void segment(const Node& a, const Node& b, PixelResult& px) const
    {
        if (!(a.medium && b.medium)) return;
        const double dt = b.t - a.t;
        if (!(dt > 0.0)) return;
        double lastKs = std::numeric_limits<double>::quiet_NaN(), lastAlpha = 0.0; // grey media: one expm1
        for (int ch = 0; ch < 3; ++ch) {
            const double ks = a.kappa[ch] + b.kappa[ch];
            if (!(ks > 0.0)) continue;
            const double alpha = ks == lastKs ? lastAlpha : -std::expm1(-0.5 * ks * dt);
            lastKs = ks;
            lastAlpha = alpha;
            const double e = (a.kappa[ch] * a.emit[ch] + b.kappa[ch] * b.emit[ch]) / ks;
            px.rgb[ch] += px.T[ch] * alpha * e;
            px.T[ch] *= 1.0 - alpha;
        }
    }

    void pixel(const Camera& cam, int x, int y, std::vector<Interval>& iv,
               ErrorAccessor* errAcc, double d1, double d2, PixelResult& px,
               Counters& c) const
    {
        const WorldRay wr = cam.ray(x, y);
        const Vec3d org = model.worldToIndex(wr.eye);
        Vec3d dir = model.worldToIndex(wr.eye + wr.dir) - org;
        const double len = dir.length();
        if (!(len > 0.0)) return;
        dir /= len;
        const double tnear = wr.t0 * len, tfar = wr.t1 * len;
        if (s.skip) {
            scene->intervals(org, dir, tnear, tfar, iv);
        } else {
            iv.clear();
            double t0, t1;
            if (clipRayToBox(domainBox, org, dir, tnear, tfar, t0, t1)) iv.push_back({t0, t1});
        }
        const double jit = s.jitter ? pixelJitter(x, y) : 0.0;
        bool hit = false;
        const bool surface = choice.shading == Shading::Surface;
        auto visit = [&](const Node& a0, const Node& b0) {
            if (surface) { // the first point inside: a crossing, or an interval that starts inside
                if (hit || !(a0.medium || b0.medium)) return;
                const Node m = a0.medium ? a0 : crossing(org, dir, a0, b0, s.newtonTolerance, c);
                hit = true;
                px.depth = m.t / len;
                surfaceHit(org + dir * m.t, wr.dir, px, c);
                return;
            }
            // Refine a boundary crossing between a0 and b0, then composite.
            if (a0.medium == b0.medium) {
                if (a0.medium && !hit) {
                    hit = true;
                    px.depth = a0.t / len;
                }
                segment(a0, b0, px);
                return;
            }
            const Node m = crossing(org, dir, a0, b0, hit ? s.newtonLaterTolerance : s.newtonTolerance, c);
            if (b0.medium) { // entering
                if (!hit) {
                    hit = true;
                    px.depth = m.t / len;
                }
                segment(m, b0, px);
            } else {
                if (!hit) { // a0 inside: the interval started in the medium
                    hit = true;
                    px.depth = a0.t / len;
                }
                segment(a0, m, px);
            }
        };
        for (const Interval& in : iv) {
            if (terminated(px.T)) break;
            Node a = node(org, dir, in.t0, c);
            ++px.samples;
            double t;
            if (s.sampling == Sampling::Uniform) {
                // Global sample grid along the ray (as vdb_render), offset by the jitter.
                t = s.step * (std::floor(in.t0 / s.step - jit) + 1.0 + jit);
            } else {
                t = in.t0 + std::max(jit, 1e-3) * stepAt(org + dir * in.t0, errAcc, d1, d2);
            }
            bool done = false;
            while (t < in.t1) {
                const Node b = node(org, dir, t, c);
                ++px.samples;
                visit(a, b);
                a = b;
                if (terminated(px.T)) {
                    done = true;
                    break;
                }
                t += s.sampling == Sampling::Uniform ? s.step : stepAt(org + dir * t, errAcc, d1, d2);
            }
            if (done) break;
            if (in.t1 > a.t) {
                const Node b = node(org, dir, in.t1, c);
                ++px.samples;
                visit(a, b);
            }
        }
    }
};

Renderer::Renderer(const model::TSplineVolume& model, const RenderSettings& settings, bool threaded)
    : mImpl(new Impl(model, settings))
{
    const auto t0 = std::chrono::steady_clock::now();
    Impl& im = *mImpl;
    const std::string err = settings.validate();
    if (!err.empty()) throw ValueError(err);
    mChoice = pickAttributes(model, settings);
    im.choice = mChoice;
    im.scalar = &model.attribute(size_t(mChoice.scalar));
    if (mChoice.color >= 0) im.color = &model.attribute(size_t(mChoice.color));
    im.boundaryThreshold = mChoice.shading == Shading::Scatter ? settings.cutoff : settings.threshold;
    if (mChoice.shading == Shading::Surface) {
        const model::FitStats& fs = im.scalar->fitStats();
        im.iso = std::isnan(settings.isovalue) ? (fs.valid ? 0.5 * (fs.valueMin + fs.valueMax) : 0.5) : settings.isovalue;
        // Inside is the side of the isovalue the background is not on.
        im.surfSign = im.scalar->background()[0] > im.iso ? -1.0 : 1.0;
        im.boundaryThreshold = 0.0;
    }
    im.boundSkip = settings.skip && settings.cellBounds && mChoice.shading != Shading::Transfer &&
                   !(mChoice.shading == Shading::Surface && im.surfSign < 0.0);
    // boundary(v) = v, or v - iso for a surface: below the threshold exactly where v is below this.
    im.valueThreshold = im.boundaryThreshold + (mChoice.shading == Shading::Surface ? im.iso : 0.0);
    // The scalar (and colour) as bricks of uniform B-spline coefficients in 16 bits, exact to
    // a reported bound (model/BrickField.h): no Bezier extraction while rendering, and memory
    // in proportion to the blocks.
    auto bricksOf = [threaded](const Attribute& a, model::BrickField& own) {
        if (a.bricks()) return a.bricks();
        own.build(a.lattice(), a.controlValues().data(), a.channels(), threaded);
        return static_cast<const model::BrickField*>(&own);
    };
    im.scalarField = bricksOf(*im.scalar, im.ownScalar);
    if (im.color) im.colorField = bricksOf(*im.color, im.ownColor);
    if (model.partCount() > 1) {
        auto partsOf = [&](size_t attr, const model::BrickField* first, std::vector<const model::BrickField*>& out) {
            out.push_back(first);
            for (size_t k = 1; k < model.partCount(); ++k) {
                im.ownParts.push_back(std::make_unique<model::BrickField>());
                out.push_back(bricksOf(model.part(attr, k), *im.ownParts.back()));
            }
        };
        partsOf(size_t(mChoice.scalar), im.scalarField, im.scalarParts);
        if (im.color) partsOf(size_t(mChoice.color), im.colorField, im.colorParts);
    }
    im.ext = settings.scatter + settings.absorb;
    for (int c = 0; c < 3; ++c) im.albedo[c] = settings.lightColor[c] * settings.scatter[c] / im.ext[c];

    const lattice::IntBox dom = model.domain();
    im.domainBox = {Vec3d(dom.lo[0], dom.lo[1], dom.lo[2]), Vec3d(dom.hi[0], dom.hi[1], dom.hi[2])};

    // Blocks that can hold visible material, by the convex-hull bound of the scalar.
    const model::ActiveBlocks& ab = model.activeBlocks();
    im.log2Block = ab.log2BlockSize();
    std::vector<openvdb::Coord> blocks;
    if (ab.empty()) { // the whole domain is active: its 8^3 blocks
        const int32_t bs = ab.blockSize();
        for (int32_t z = dom.lo[2] / bs; z * bs < dom.hi[2]; ++z)
            for (int32_t y = dom.lo[1] / bs; y * bs < dom.hi[1]; ++y)
                for (int32_t x = dom.lo[0] / bs; x * bs < dom.hi[0]; ++x) blocks.emplace_back(x, y, z);
    } else {
        blocks = ab.sortedBlocks();
    }
    im.blocks = blocks.size();
    // Each block splits into sub-boxes of skipBoxSize voxels; a sub-box goes into the BVH when
    // the convex-hull bound of the scalar over it can reach the threshold. Smaller boxes start
    // rays closer to the material (fewer empty samples) at the cost of more boxes per ray.
    const int32_t bs = ab.blockSize();
    const int32_t sub = std::min<int32_t>(bs, std::max(1, settings.skipBoxSize));
    const int32_t per = bs / sub, perBlock = per * per * per;
    std::vector<uint8_t> visible(blocks.size() * size_t(perBlock), 0);
    // Whole blocks are bounded by the range of their anchors' values, which sums no lazy
    // brick (on a block the coefficient bound is rarely tighter: the same boxes on the fog
    // and procedural benchmark scenes); smaller boxes need the coefficients.
    const model::BrickField::Bounds boundsMode =
        sub == bs ? model::BrickField::Bounds::Cheap : model::BrickField::Bounds::Coefficients;
    util::forRange(blocks.size(), threaded, 16, [&](size_t b, size_t e) {
        std::vector<uint8_t> present(im.scalarParts.size() + 1, 0); // a model of materials: labels in the block
        for (size_t i = b; i < e; ++i) {
            const openvdb::CoordBBox vb = ab.blockBox(blocks[i]);
            if (!im.scalarParts.empty()) {
                const model::LabelTree& labels = *ab.labels();
                std::fill(present.begin(), present.end(), 0);
                if (const auto* leaf = labels.probeConstLeaf(vb.min()))
                    for (auto it = leaf->cbeginValueOn(); it; ++it) present[*it] = 1;
                else
                    present[labels.getValue(vb.min())] = 1;
            }
            for (int q = 0; q < perBlock; ++q) {
                const Vec3d lo(vb.min()[0] - 0.5 + sub * (q % per), vb.min()[1] - 0.5 + sub * ((q / per) % per),
                               vb.min()[2] - 0.5 + sub * (q / (per * per)));
                const Vec3d hi = lo + Vec3d(sub);
                double vmin = 0, vmax = 0;
                if (im.scalarParts.empty()) {
                    if (!im.scalarField->valueBounds(lo, hi, &vmin, &vmax, boundsMode)) continue;
                } else {
                    // A model of materials: the bounds of the parts of the materials in the block.
                    bool any = false;
                    for (size_t k = 0; k < im.scalarParts.size(); ++k) {
                        double a = 0, z = 0;
                        if (!present[k + 1] || !im.scalarParts[k]->valueBounds(lo, hi, &a, &z, boundsMode)) continue;
                        vmin = any ? std::min(vmin, a) : a;
                        vmax = any ? std::max(vmax, z) : z;
                        any = true;
                    }
                    if (!any) continue;
                }
                const double omax = mChoice.shading == Shading::Transfer  ? settings.transfer.maxOpacity(vmin, vmax)
                                     : mChoice.shading == Shading::Surface ? (im.surfSign > 0 ? vmax - im.iso : im.iso - vmin)
                                                                           : vmax;
                visible[i * size_t(perBlock) + size_t(q)] = omax >= im.boundaryThreshold ? 1 : 0;
            }
        }
    });
    // Visible sub-boxes on the integer grid of sub-box edges; groups of 2x2x2 present boxes
    // merge into one box of twice the edge, up to three times (fewer, larger primitives: a ray
    // through a dense interior meets a few boxes instead of one per block; the union, and so
    // the merged intervals, are the same).
    struct GridBox {
        openvdb::Coord c; // lower corner in units of the box edge
        int level;        // edge = sub << level
    };
    // With a voxel mask, the sub-boxes of partial blocks shrink to the bounding box of their
    // active voxels and merge with nothing: a ray then enters a cropped or masked volume at
    // its face, found exactly by the box query instead of by the first sample past it.
    im.voxelMasked = ab.hasVoxelMask();
    std::vector<openvdb::Coord> cur;
    std::vector<openvdb::CoordBBox> clippedBoxes; // voxel boxes
    for (size_t i = 0; i < blocks.size(); ++i) {
        const auto* partial = ab.partialBlock(blocks[i]);
        openvdb::CoordBBox act;
        if (partial) partial->evalActiveBoundingBox(act, /*visitVoxels=*/true);
        for (int q = 0; q < perBlock; ++q) {
            if (!visible[i * size_t(perBlock) + size_t(q)]) continue;
            const openvdb::Coord c(blocks[i][0] * per + q % per, blocks[i][1] * per + (q / per) % per,
                                   blocks[i][2] * per + q / (per * per));
            if (!partial) {
                cur.push_back(c);
                continue;
            }
            const openvdb::Coord lo(c[0] * sub, c[1] * sub, c[2] * sub);
            openvdb::CoordBBox vb(lo, lo.offsetBy(sub - 1));
            vb.intersect(act);
            if (!vb.empty()) clippedBoxes.push_back(vb);
        }
    }
    std::vector<GridBox> grid;
    auto parentOf = [](const openvdb::Coord& c) { return openvdb::Coord(c[0] >> 1, c[1] >> 1, c[2] >> 1); };
    auto less = [](const openvdb::Coord& a, const openvdb::Coord& b) {
        return a[2] < b[2] || (a[2] == b[2] && (a[1] < b[1] || (a[1] == b[1] && a[0] < b[0])));
    };
    for (int level = 0; level < 3 && !cur.empty(); ++level) {
        std::sort(cur.begin(), cur.end(), [&](const openvdb::Coord& a, const openvdb::Coord& b) {
            const openvdb::Coord pa = parentOf(a), pb = parentOf(b);
            return less(pa, pb) || (pa == pb && less(a, b));
        });
        std::vector<openvdb::Coord> next;
        for (size_t i = 0; i < cur.size();) {
            size_t j = i;
            while (j < cur.size() && parentOf(cur[j]) == parentOf(cur[i])) ++j;
            if (j - i == 8) next.push_back(parentOf(cur[i]));
            else
                for (size_t k = i; k < j; ++k) grid.push_back({cur[k], level});
            i = j;
        }
        cur.swap(next);
    }
    for (const openvdb::Coord& c : cur) grid.push_back({c, 3});
    std::vector<Box> boxes;
    Box bounds{Vec3d(std::numeric_limits<double>::max()), Vec3d(-std::numeric_limits<double>::max())};
    for (const GridBox& g : grid) {
        const int32_t edge = sub << g.level;
        const openvdb::Coord lo(g.c[0] * edge, g.c[1] * edge, g.c[2] * edge);
        clippedBoxes.emplace_back(lo, lo.offsetBy(edge - 1));
    }
    for (const openvdb::CoordBBox& vb : clippedBoxes) {
        Box b{vb.min().asVec3d() - Vec3d(0.5), vb.max().asVec3d() + Vec3d(0.5)};
        for (int a = 0; a < 3; ++a) { // the model is defined on its domain only
            b.lo[a] = std::max(b.lo[a], im.domainBox.lo[a]);
            b.hi[a] = std::min(b.hi[a], im.domainBox.hi[a]);
        }
        if (!(b.lo[0] < b.hi[0] && b.lo[1] < b.hi[1] && b.lo[2] < b.hi[2])) continue;
        for (int a = 0; a < 3; ++a) {
            bounds.lo[a] = std::min(bounds.lo[a], b.lo[a]);
            bounds.hi[a] = std::max(bounds.hi[a], b.hi[a]);
        }
        boxes.push_back(b);
    }
    im.visibleBlocks = boxes.size();
    im.scene.reset(new BlockScene(std::move(boxes)));

    if (mChoice.shading == Shading::Scatter && im.visibleBlocks > 0) {
        ShadowSettings ss;
        // The light direction in index space (directions map by the linear part).
        const Vec3d c0 = model.worldToIndex(Vec3d(0.0));
        ss.lightDir = model.worldToIndex(settings.lightDir.unitSafe()) - c0;
        ss.gain = settings.gain;
        ss.offset = settings.shadowStep;
        ss.spacing = settings.shadowGrid;
        ss.cutoff = settings.cutoff;
        ss.lazy = true; // columns from the light down to the visible samples only
        const Impl* imp = &im;
        const double bg = im.scalar->background()[0];
        auto density = [&model, imp, bg](const Vec3d* p, size_t n, double* out) {
            EvalResult r;
            for (size_t i = 0; i < n; ++i)
                out[i] = model.isActiveAt(p[i]) && imp->scalarFieldAt(p[i])->eval(p[i], 0, r) ? r.value[0] : bg;
        };
        im.shadow.reset(new ShadowGrid(bounds, ss, density, threaded));
        im.shadowPoints = im.shadow->pointCount();
    }

    // Adaptive sampling: block error field and thresholds.
    if (settings.sampling == Sampling::Adaptive) {
        std::vector<const Attribute*> errAttrs{im.scalar};
        if (im.color) errAttrs.insert(errAttrs.begin(), im.color); // thesis: the colour error
        const model::FitStats fs = model.fitStats(size_t(mChoice.color >= 0 ? mChoice.color : mChoice.scalar));
        mD1 = settings.d1 >= 0 ? settings.d1 : (fs.valid ? fs.meanError : 0.0);
        mD2 = settings.d2 >= 0 ? settings.d2 : (fs.valid ? 0.5 * (fs.meanError + fs.maxError) : 0.0);
        if (mD2 < mD1) mD2 = mD1;
        const std::vector<openvdb::Coord> sorted = ab.sortedBlocks();
        bool have = false;
        im.errorTree.reset(new openvdb::FloatTree(0.0f));
        for (const Attribute* a : errAttrs) {
            const std::vector<float>& be = a->blockErrors();
            if (be.size() != sorted.size() || be.empty()) continue;
            have = true;
            openvdb::tree::ValueAccessor<openvdb::FloatTree> acc(*im.errorTree);
            for (size_t i = 0; i < sorted.size(); ++i)
                acc.setValue(sorted[i], std::max(acc.getValue(sorted[i]), be[i]));
        }
        if (!have)
            throw ValueError("adaptive sampling needs the per-block fitting errors that vdb2ts stores; "
                             "this model has none (use --sampling uniform)");
    }
    im.setupSeconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

Renderer::~Renderer() = default;

openvdb::BBoxd activeIndexBox(const model::TSplineVolume& m, const std::string& attribute)
{
    const std::string bb = m.meta("grid." + attribute + ".active_bbox");
    std::istringstream is(bb);
    double v[6];
    bool ok = !bb.empty();
    for (int i = 0; i < 6 && ok; ++i) ok = bool(is >> v[i]);
    if (ok) return openvdb::BBoxd(Vec3d(v[0], v[1], v[2]), Vec3d(v[3], v[4], v[5]));
    return activeBlocksIndexBox(m);
}

openvdb::BBoxd activeBlocksIndexBox(const model::TSplineVolume& m)
{
    const model::ActiveBlocks& ab = m.activeBlocks();
    if (ab.empty()) {
        const lattice::IntBox d = m.domain();
        return openvdb::BBoxd(Vec3d(d.lo[0], d.lo[1], d.lo[2]), Vec3d(d.hi[0] - 1, d.hi[1] - 1, d.hi[2] - 1));
    }
    openvdb::CoordBBox box;
    for (const openvdb::Coord& b : ab.sortedBlocks()) box.expand(ab.blockBox(b));
    return openvdb::BBoxd(box.min().asVec3d(), box.max().asVec3d());
}

Vec3d Renderer::defaultTarget() const
{
    return mImpl->model.indexToWorld(activeIndexBox(mImpl->model, mImpl->scalar->name()).getCenter());
}

Image Renderer::render(const Camera& cam, RenderStats* stats, bool threaded) const
{
    const Impl& im = *mImpl;
    const auto t0 = std::chrono::steady_clock::now();
    Image img;
    img.fullWidth = cam.width();
    img.fullHeight = cam.height();
    img.window = im.s.window;
    if (img.window.empty()) img.window = {0, cam.width() - 1, 0, cam.height() - 1};
    const PixelWindow& w = img.window;
    if (w.x0 < 0 || w.y0 < 0 || w.x1 >= cam.width() || w.y1 >= cam.height())
        throw ValueError("the pixel window lies outside the " + std::to_string(cam.width()) + "x" +
                         std::to_string(cam.height()) + " frame");
    const size_t npx = size_t(img.width()) * size_t(img.height());
    img.rgba.assign(npx * 4, 0.0f);
    img.depth.assign(npx, std::numeric_limits<float>::infinity());
    if (im.s.aovs) {
        img.samples.assign(npx, 0.0f);
        img.transmittance.assign(npx, 1.0f);
        if (mChoice.shading == Shading::Surface) img.normal.assign(3 * npx, 0.0f);
    }
    constexpr int kTile = 16;
    const int tilesX = (img.width() + kTile - 1) / kTile, tilesY = (img.height() + kTile - 1) / kTile;
    const size_t ntiles = size_t(tilesX) * size_t(tilesY);
    std::atomic<uint64_t> aSamples{0}, aEvals{0}, aSolves{0}, aIters{0}, aFails{0}, aBoundSkips{0};
    std::atomic<size_t> tilesDone{0};
    std::atomic<bool> cancelled{false};
    std::mutex progressMutex;
    const double d1 = mD1, d2 = mD2;

    auto renderTiles = [&](size_t tb, size_t te) {
        std::vector<Interval> iv;
        std::unique_ptr<ErrorAccessor> acc;
        if (im.errorTree) acc.reset(new ErrorAccessor(*im.errorTree));
        Counters c;
        for (size_t tile = tb; tile < te; ++tile) {
            if (cancelled.load(std::memory_order_relaxed) || (im.s.cancel && im.s.cancel())) {
                cancelled = true;
                break;
            }
            const int tx = int(tile % size_t(tilesX)), ty = int(tile / size_t(tilesX));
            for (int y = w.y0 + ty * kTile; y <= std::min(w.y1, w.y0 + ty * kTile + kTile - 1); ++y)
                for (int x = w.x0 + tx * kTile; x <= std::min(w.x1, w.x0 + tx * kTile + kTile - 1); ++x) {
                    Impl::PixelResult px;
                    im.pixel(cam, x, y, iv, acc.get(), d1, d2, px, c);
                    const double Tm = (px.T[0] + px.T[1] + px.T[2]) / 3.0;
                    const size_t o = size_t(y - w.y0) * size_t(img.width()) + size_t(x - w.x0);
                    for (int ch = 0; ch < 3; ++ch)
                        img.rgba[o * 4 + size_t(ch)] = float(px.rgb[ch] + px.T[ch] * im.s.background[size_t(ch)]);
                    img.rgba[o * 4 + 3] = float((1.0 - Tm) + Tm * im.s.background[3]);
                    img.depth[o] = float(px.depth);
                    if (im.s.aovs) {
                        img.samples[o] = float(px.samples);
                        img.transmittance[o] = float(Tm);
                        if (!img.normal.empty())
                            for (int ch = 0; ch < 3; ++ch) img.normal[3 * o + size_t(ch)] = float(px.normal[ch]);
                    }
                    c.samples += px.samples;
                }
            const size_t done = ++tilesDone;
            if (im.s.progress && (done % 64 == 0 || done == ntiles)) {
                std::lock_guard<std::mutex> lock(progressMutex);
                im.s.progress(double(done) / double(ntiles));
            }
        }
        aSamples += c.samples;
        aEvals += c.evaluations;
        aSolves += c.newtonSolves;
        aIters += c.newtonIterations;
        aFails += c.newtonFailures;
        aBoundSkips += c.boundSkips;
    };
    util::forRange(ntiles, threaded, 1, renderTiles);
    if (cancelled) throw Cancelled("render cancelled");

    if (stats) {
        stats->rays = npx;
        stats->samples = aSamples;
        stats->evaluations = aEvals;
        stats->newtonSolves = aSolves;
        stats->newtonIterations = aIters;
        stats->newtonFailures = aFails;
        stats->boundSkips = aBoundSkips;
        stats->blocks = im.blocks;
        stats->visibleBlocks = im.visibleBlocks;
        stats->shadowGridPoints = im.shadowPoints;
        stats->shadowGridEvaluated = im.shadow ? im.shadow->evaluatedPointCount() : 0;
        stats->setupSeconds = im.setupSeconds;
        std::vector<std::pair<const model::BrickField*, const Attribute*>> fields;
        if (im.scalarParts.empty()) {
            fields = {{im.scalarField, im.scalar}, {im.colorField, im.color}};
        } else {
            for (const auto* f : im.scalarParts) fields.emplace_back(f, im.scalar);
            for (const auto* f : im.colorParts) fields.emplace_back(f, im.color);
        }
        for (const auto& fa : fields)
            if (fa.first) { // two attributes: the scalar and the colour are distinct
                const model::BrickField* f = fa.first;
                stats->fieldBlocks += f->blockCount();
                stats->fieldBricks += f->brickCount();
                stats->fieldBricksBuilt += f->builtBrickCount();
                stats->fieldBytes += f->memoryBytes();
                stats->fieldQuantisedBricks += f->quantisedBrickCount();
                const model::FitStats& fs = fa.second->fitStats();
                const double range = fs.valid && fs.valueMax > fs.valueMin ? fs.valueMax - fs.valueMin : 0.0;
                for (int c = 0; c < f->channels(); ++c)
                    stats->fieldQuantisationError = std::max(stats->fieldQuantisationError,
                                                             range > 0.0 ? 100.0 * f->quantisationError(c) / range
                                                                         : f->quantisationError(c));
            }
        stats->renderSeconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    }
    return img;
}

} // namespace render
} // namespace tsvdb
