// SPDX-License-Identifier: Apache-2.0
/// @file tsrender/main.cc
/// @brief tsrender: ray-cast a .ts model into an EXR (or a PNG / PPM preview).
///
/// The camera, output and dense-volume flags are those of OpenVDB's vdb_render, with its
/// names, meanings and defaults (single-dash long names such as -res are accepted, as are
/// --res), so a pipeline can switch renderers by changing the program name. The tsvdb
/// additions use double dashes.
///
/// Exit codes: 0 success, 1 error (unreadable model, unwritable output, ...), 2 bad usage.

#include <tsvdb/Exception.h>
#include <tsvdb/tsvdb.h>
#include <tsvdb/Version.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/render/Camera.h>
#include <tsvdb/render/ImageIo.h>
#include <tsvdb/render/Renderer.h>
#include <tsvdb/util/Json.h>
#include <tsvdb/util/Memory.h>
#include <tsvdb/util/Parse.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>
#include <tbb/global_control.h>

#include <unistd.h>
#include <zlib.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <memory>
#include <set>
#include <sstream>

using namespace tsvdb;
using render::Vec3d;
using Clock = std::chrono::steady_clock;

namespace {

const char* kProg = "tsrender";

std::vector<double> parseList(const std::string& s, const std::string& flag) { return util::parseNumbers(s, flag); }

Vec3d parseVec3(const std::string& s, const std::string& flag)
{
    const std::array<double, 3> v = util::parseTriple(s, flag);
    return Vec3d(v[0], v[1], v[2]);
}

struct Options {
    std::string input, output, statsPath;
    // vdb_render's flags (strings parsed after CLI11 so errors name the flag)
    std::string res = "1920x1080", camera = "perspective", translate, rotate, lookat, up = "0,1,0";
    double focal = 50.0, aperture = 41.2136, fov = 0.0, znear = 1e-3, zfar = std::numeric_limits<float>::max();
    double frame = 1.0;
    bool autoframe = false;
    int cpus = 0;
    std::string compression = "zip", name, color;
    std::string absorb = "0.1", scatter = "1.5", light = "0.3,0.3,0,0.7,0.7,0.7";
    double gain = 0.2, cutoff = 0.005, step = 1.0, shadowstep = 3.0;
    bool verbose = false;
    // tsvdb's
    std::string labels, palette = "0.9,0.3,0.2;0.2,0.6,0.9;0.95,0.8,0.2;0.3,0.8,0.3;0.7,0.4,0.9;0.9,0.5,0.7;0.5,0.9,0.9;0.6,0.6,0.6";
    std::string shading = "auto", transfer, sampling = "uniform", background = "0,0,0,0", crop, aov;
    std::string maxMemory;
    double threshold = 1e-3, opacityScale = 1.0, shadowGrid = 2.0, d1 = -1, d2 = -1;
    double isovalue = std::numeric_limits<double>::quiet_NaN();
    int skipBox = 8;
    bool noSkip = false, noCellBounds = false, noJitter = false, half = false, progress = false;
};

/// Turn vdb_render-style single-dash long options (-res) into CLI11's --res, and glue a
/// value that looks like a negative number to its option (--translate=-1,0,3).
std::vector<std::string> normaliseArgs(int argc, char** argv, const std::set<std::string>& valued)
{
    std::vector<std::string> out;
    for (int i = 1; i < argc; ++i) {
        std::string a = argv[i];
        if (a.size() > 2 && a[0] == '-' && a[1] != '-' && std::isalpha(static_cast<unsigned char>(a[1])) &&
            std::isalpha(static_cast<unsigned char>(a[2])))
            a = "-" + a;
        const std::string key = a.substr(0, a.find('='));
        if (a.find('=') == std::string::npos && valued.count(key) && i + 1 < argc) {
            const std::string next = argv[i + 1];
            if (next.size() > 1 && next[0] == '-' &&
                (std::isdigit(static_cast<unsigned char>(next[1])) || next[1] == '.')) {
                out.push_back(a + "=" + next);
                ++i;
                continue;
            }
        }
        out.push_back(a);
    }
    return out;
}

std::string hex32(uint32_t v)
{
    char b[16];
    std::snprintf(b, sizeof b, "%08x", v);
    return b;
}

} // namespace

int main(int argc, char** argv)
{
    Options o;
    CLI::App app{"tsrender: ray-cast a tsvdb T-spline model (.ts) with empty-space skipping, Newton "
                 "boundary refinement and emission-absorption compositing",
                 kProg};
    app.add_option("model", o.input, "input model (.ts)")->required();
    app.add_option("output", o.output, "output image (.exr, .png or .ppm)")->required();
    std::set<std::string> valued;
    auto opt = [&](const std::string& names, auto& var, const std::string& help) {
        CLI::Option* op = app.add_option(names, var, help)->capture_default_str();
        std::stringstream ss(names);
        std::string n;
        while (std::getline(ss, n, ',')) valued.insert(n);
        return op;
    };
    // vdb_render's camera and output flags
    opt("--res", o.res, "image size WxH");
    opt("--camera", o.camera, "persp[ective] or ortho[graphic]");
    opt("-t,--translate", o.translate, "camera translation X,Y,Z (default 0,0,0)");
    opt("-r,--rotate", o.rotate, "camera rotation in degrees X,Y,Z (default: look at the centre of the volume)");
    opt("--lookat", o.lookat, "rotate the camera to point at X,Y,Z");
    opt("--up", o.up, "vector that points up after rotation with -lookat");
    opt("--focal", o.focal, "perspective focal length in mm");
    opt("--aperture", o.aperture, "perspective aperture in mm");
    opt("--fov", o.fov, "perspective field of view in degrees (instead of -focal)");
    opt("--near", o.znear, "near plane depth");
    opt("--far", o.zfar, "far plane depth");
    opt("--frame", o.frame, "orthographic frame width in world units");
    app.add_flag("--autoframe", o.autoframe,
                 "move the camera back along its view direction until the active region fills the image "
                 "(-translate then only gives the direction it looks from, with -lookat or the default aim)");
    opt("--cpus", o.cpus, "rendering threads (0 = all, 1 = no threading)");
    opt("--compression", o.compression, "EXR compression: none, rle or zip");
    opt("--name", o.name, "scalar attribute to render (opacity, density or transfer input)");
    opt("--color", o.color, "colour (vec3) attribute for emission shading");
    // vdb_render's dense-volume flags
    opt("--absorb", o.absorb, "absorption coefficients R,G,B");
    opt("--scatter", o.scatter, "scattering coefficients R,G,B");
    opt("--light", o.light, "light direction X,Y,Z and optional colour R,G,B");
    opt("--gain", o.gain, "amount of scatter along the shadow ray");
    opt("--cutoff", o.cutoff, "density and transmittance cutoff");
    opt("--step", o.step, "primary step in voxels (tau0 of adaptive sampling)");
    opt("--shadowstep", o.shadowstep, "shadow step in voxels (where the precomputed shadow integral starts)");
    app.add_flag("-v", o.verbose, "print the effective settings and timings");
    // tsvdb's own
    opt("--shading", o.shading,
        "auto, emission, transfer, scatter or surface (the isosurface at --isovalue, lit with the model's exact normals)");
    opt("--isovalue", o.isovalue, "surface shading: the isovalue (default: the middle of the attribute's value range)");
    opt("--transfer", o.transfer, "transfer function: 'V:R,G,B,A;...', 'ramp:LO:HI', or a table file");
    opt("--threshold", o.threshold, "boundary opacity for emission/transfer shading (Z and Newton)");
    opt("--opacity-scale", o.opacityScale, "multiply extinction (emission/transfer)");
    opt("--sampling", o.sampling, "uniform or adaptive (steps tau0, tau0/5, tau0/10 by local fit error)");
    opt("--d1", o.d1, "adaptive threshold d1, fraction of range (default: the model's mean error)");
    opt("--d2", o.d2, "adaptive threshold d2 (default: (mean + max) / 2)");
    opt("--shadow-grid", o.shadowGrid, "spacing of the precomputed shadow transmittance grid, voxels");
    opt("--skip-box", o.skipBox, "edge of the empty-space skipping boxes in voxels: 1, 2, 4 or 8");
    opt("--background", o.background, "premultiplied background R,G,B,A composited last");
    opt("--crop", o.crop, "render only pixels x0,x1,y0,y1 (inclusive): an EXR data window");
    opt("--aov", o.aov, "extra EXR channels: samples,transmittance[,normal] (normal: N.x/N.y/N.z, surface shading)");
    opt("--max-memory", o.maxMemory,
        "refuse, before rendering, an image whose buffers would take tsrender past this size, e.g. 4G "
        "(default: the memory available at start plus what tsrender holds then)");
    opt("--stats", o.statsPath, "write render statistics as JSON");
    opt("--labels", o.labels, "label grid from tsclassify (.vdb): colour each label, hide unlabelled voxels");
    opt("--palette", o.palette, "label colours 'R,G,B;R,G,B;...' (label k takes colour k, cycled)");
    app.add_flag("--half", o.half, "write RGBA as half floats");
    app.add_flag("--no-skip", o.noSkip, "march the whole domain box (no empty-space skipping)");
    app.add_flag("--no-cell-bounds", o.noCellBounds,
                 "evaluate every sample, also those whose cell's bound keeps them below the threshold (same image, slower)");
    app.add_flag("--no-jitter", o.noJitter, "no per-pixel jitter of the sample offsets");
    app.add_flag("--progress", o.progress, "report progress on stderr (default when stderr is a terminal)");
    app.set_version_flag("--version", std::string("tsrender ") + TSVDB_VERSION_STRING + " (library " +
                                          libraryVersion() + ", OpenVDB " + openvdb::getLibraryVersionString() + ")");
    app.footer("Exit codes: 0 success, 1 error, 2 bad usage.");

    std::vector<std::string> args = normaliseArgs(argc, argv, valued);
    std::reverse(args.begin(), args.end()); // CLI11 parses a reversed vector
    try {
        app.parse(args);
    } catch (const CLI::ParseError& e) {
        if (e.get_exit_code() != 0) {
            std::cerr << kProg << ": " << e.what() << " (see --help)\n";
            return tool::kUsageError;
        }
        return app.exit(e);
    }
    // --transfer names a table file when one of that name exists (else it is an inline spec).
    if (const int rc = tool::refuseOverwritingInputs(
            kProg, {{"model", o.input}, {"--labels", o.labels}, {"--transfer", o.transfer}},
            {{"output", o.output}, {"--stats", o.statsPath}});
        rc >= 0)
        return rc;

    render::CameraSettings cs;
    render::RenderSettings rs;
    render::ExrOptions exr;
    uint64_t maxMemory = 0;
    try {
        // ---- settings (any problem here is bad usage) ----
        {
            const std::string r = o.res;
            const size_t x = r.find_first_of("x,");
            if (x == std::string::npos) throw ValueError("-res: expected WxH, got '" + r + "'");
            const std::vector<double> w = parseList(r.substr(0, x), "-res"), h = parseList(r.substr(x + 1), "-res");
            if (w.size() != 1 || h.size() != 1 || w[0] != std::floor(w[0]) || h[0] != std::floor(h[0]))
                throw ValueError("-res: expected WxH, got '" + r + "'");
            if (!(w[0] >= 1 && h[0] >= 1 && w[0] <= 65536 && h[0] <= 65536))
                throw ValueError("-res: expected WxH between 1x1 and 65536x65536, got '" + r + "'");
            cs.width = int(std::min(w[0], 1e6));
            cs.height = int(std::min(h[0], 1e6));
        }
        if (o.camera.rfind("persp", 0) == 0) cs.perspective = true;
        else if (o.camera.rfind("ortho", 0) == 0) cs.perspective = false;
        else throw ValueError("-camera: expected perspective or orthographic, got '" + o.camera + "'");
        if (!o.translate.empty()) cs.translate = parseVec3(o.translate, "-translate");
        if (!o.rotate.empty() && !o.lookat.empty()) throw ValueError("specify -lookat or -rotate, but not both");
        if (!o.rotate.empty()) cs.rotate = parseVec3(o.rotate, "-rotate");
        cs.up = parseVec3(o.up, "-up");
        if (app.count("--fov") && app.count("--focal")) throw ValueError("specify -focal or -fov, but not both");
        cs.aperture = o.aperture;
        cs.focal = o.focal;
        if (app.count("--fov")) {
            if (!(o.fov > 0.0 && o.fov < 180.0)) throw ValueError("-fov: expected 0 < fov < 180");
            cs.focal = render::CameraSettings::fovToFocal(o.fov, o.aperture);
        }
        cs.znear = o.znear;
        cs.zfar = o.zfar;
        cs.frame = o.frame;
        if (o.cpus < 0) throw ValueError("-cpus: expected N >= 0");
        if (o.compression == "none") exr.compression = render::ExrCompression::None;
        else if (o.compression == "rle") exr.compression = render::ExrCompression::Rle;
        else if (o.compression == "zip") exr.compression = render::ExrCompression::Zip;
        else throw ValueError("-compression: expected none, rle or zip, got '" + o.compression + "'");
        if (!render::isSupportedImagePath(o.output))
            throw ValueError(o.output + ": unsupported image format (expected .exr, .png or .ppm)");

        rs.attribute = o.name;
        rs.color = o.color;
        rs.absorb = parseVec3(o.absorb, "-absorb");
        rs.scatter = parseVec3(o.scatter, "-scatter");
        {
            const std::vector<double> l = parseList(o.light, "-light");
            if (l.size() != 3 && l.size() != 6) throw ValueError("-light: expected X,Y,Z[,R,G,B]");
            rs.lightDir = Vec3d(l[0], l[1], l[2]);
            if (l.size() == 6) rs.lightColor = Vec3d(l[3], l[4], l[5]);
        }
        rs.gain = o.gain;
        rs.cutoff = o.cutoff;
        rs.step = o.step;
        rs.shadowStep = o.shadowstep;
        rs.shadowGrid = o.shadowGrid;
        if (o.shading == "auto") rs.shading = render::Shading::Auto;
        else if (o.shading == "emission") rs.shading = render::Shading::Emission;
        else if (o.shading == "transfer") rs.shading = render::Shading::Transfer;
        else if (o.shading == "scatter") rs.shading = render::Shading::Scatter;
        else if (o.shading == "surface") rs.shading = render::Shading::Surface;
        else throw ValueError("--shading: expected auto, emission, transfer, scatter or surface, got '" + o.shading + "'");
        if (app.count("--isovalue") && !std::isfinite(o.isovalue)) throw ValueError("--isovalue: expected a finite number");
        rs.isovalue = o.isovalue;
        if (!o.transfer.empty()) {
            std::ifstream probe(o.transfer);
            rs.transfer = probe.good() ? render::TransferFunction::readTable(o.transfer)
                                       : render::TransferFunction::parse(o.transfer);
        }
        rs.threshold = o.threshold;
        rs.opacityScale = o.opacityScale;
        if (o.sampling == "uniform") rs.sampling = render::Sampling::Uniform;
        else if (o.sampling == "adaptive") rs.sampling = render::Sampling::Adaptive;
        else throw ValueError("--sampling: expected uniform or adaptive, got '" + o.sampling + "'");
        rs.d1 = o.d1;
        rs.d2 = o.d2;
        rs.skip = !o.noSkip;
        rs.cellBounds = !o.noCellBounds;
        rs.skipBoxSize = o.skipBox;
        rs.jitter = !o.noJitter;
        {
            const std::vector<double> b = parseList(o.background, "--background");
            if (b.size() != 3 && b.size() != 4) throw ValueError("--background: expected R,G,B[,A]");
            for (size_t i = 0; i < 4; ++i) rs.background[i] = i < b.size() ? b[i] : 1.0;
        }
        if (!o.crop.empty()) {
            const std::vector<double> c = parseList(o.crop, "--crop");
            if (c.size() != 4) throw ValueError("--crop: expected x0,x1,y0,y1");
            rs.window = {int(c[0]), int(c[1]), int(c[2]), int(c[3])};
            if (rs.window.empty() || rs.window.x0 < 0 || rs.window.y0 < 0 || rs.window.x1 >= cs.width ||
                rs.window.y1 >= cs.height)
                throw ValueError("--crop: expected 0 <= x0 <= x1 < width and 0 <= y0 <= y1 < height, got " + o.crop);
        }
        if (!o.aov.empty()) {
            std::stringstream ss(o.aov);
            std::string a;
            while (std::getline(ss, a, ','))
                if (a != "samples" && a != "transmittance" && a != "normal")
                    throw ValueError("--aov: expected samples, transmittance or normal, got '" + a + "'");
                else if (a == "normal" && rs.shading != render::Shading::Surface)
                    throw ValueError("--aov normal: needs --shading surface");
            rs.aovs = exr.writeAovs = true;
        }
        exr.half = o.half;
        exr.threads = o.cpus;
        maxMemory = o.maxMemory.empty() ? util::availableMemoryBytes() + util::residentBytes()
                                        : util::parseMemorySize(o.maxMemory, "--max-memory");
        for (const auto& c : util::parseColours(o.palette, "--palette")) rs.palette.emplace_back(c[0], c[1], c[2]);
        if (const std::string e = rs.validate(); !e.empty()) throw ValueError(e);
        if (const std::string e = cs.validate(); !e.empty()) throw ValueError(e);
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return tool::kUsageError;
    }

    try {
        const auto t0 = Clock::now();
        const auto threads = tool::limitThreads(o.cpus);
        openvdb::initialize();
        const std::vector<uint8_t> bytes = io::readFileBytes(o.input);
        // The attributes as bricks, the form the renderer evaluates: no Bezier elements.
        io::ReadOptions ro;
        ro.extraction = model::Extraction::Bricks;
        ro.evaluationOnly = true;
        const model::TSplineVolume m = io::deserializeModel(bytes.data(), bytes.size(), o.input, ro);
        const uint32_t checksum = uint32_t(crc32(0L, bytes.data(), uInt(bytes.size())));
        if (!o.labels.empty()) {
            const openvdb::GridPtrVec lg = io::readVdbGrids(o.labels);
            for (const auto& g : lg)
                if (!rs.labels && (rs.labels = openvdb::GridBase::grid<openvdb::Int32Grid>(g))) break;
            if (!rs.labels) throw ValueError(o.labels + ": no Int32 label grid (write one with tsclassify)");
        }
        const double readSeconds = std::chrono::duration<double>(Clock::now() - t0).count();

        const bool progress = o.progress || ::isatty(2);
        if (progress)
            rs.progress = [](double f) { std::fprintf(stderr, "\r%s: rendering %3.0f%%%s", kProg, 100 * f, f >= 1 ? "\n" : ""); };
        const bool threaded = o.cpus != 1;
        {
            // The image and the writer's copy of it: RGBA and Z (and the AOVs) as 32-bit floats.
            const bool crop = !rs.window.empty();
            const double pixels = crop ? double(rs.window.x1 - rs.window.x0 + 1) * double(rs.window.y1 - rs.window.y0 + 1)
                                       : double(cs.width) * double(cs.height);
            const double channels = 5.0 + (rs.aovs ? (rs.shading == render::Shading::Surface ? 5.0 : 2.0) : 0.0);
            util::checkMemory(uint64_t(2.0 * pixels * channels * 4.0), util::residentBytes(), maxMemory,
                              "a " + std::to_string(cs.width) + "x" + std::to_string(cs.height) + " image",
                              "lower -res (or --crop), or raise --max-memory");
        }
        render::Renderer renderer(m, rs, threaded);
        if (o.lookat.empty() && o.rotate.empty()) { // vdb_render: look at the centre of the volume
            cs.lookat = true;
            cs.target = renderer.defaultTarget();
        } else if (!o.lookat.empty()) {
            cs.lookat = true;
            cs.target = parseVec3(o.lookat, "-lookat");
        }
        if (o.autoframe) {
            RenderOptions ro;
            ro.settings = rs;
            ro.camera = cs;
            ro.frame = true;
            cs = cameraFor(m, ro);
        }
        const render::Camera camera(cs);
        if (o.verbose) {
            const auto& ch = renderer.choice();
            std::ostringstream s;
            s << kProg << ": settings: shading " << render::shadingName(ch.shading) << ", attribute '"
              << m.attribute(size_t(ch.scalar)).name() << "'";
            if (ch.color >= 0) s << ", colour '" << m.attribute(size_t(ch.color)).name() << "'";
            s << ", -res " << cs.width << "x" << cs.height << ", -camera " << (cs.perspective ? "perspective" : "orthographic")
              << ", -translate " << cs.translate[0] << "," << cs.translate[1] << "," << cs.translate[2];
            if (cs.lookat) s << ", -lookat " << cs.target[0] << "," << cs.target[1] << "," << cs.target[2];
            else s << ", -rotate " << cs.rotate[0] << "," << cs.rotate[1] << "," << cs.rotate[2];
            s << ", -focal " << cs.focal << ", -aperture " << cs.aperture << ", -step " << rs.step
              << ", -shadowstep " << rs.shadowStep << ", -cutoff " << rs.cutoff << ", -gain " << rs.gain
              << ", -absorb " << rs.absorb << ", -scatter " << rs.scatter << ", -light " << rs.lightDir << " " << rs.lightColor
              << ", --threshold " << rs.threshold << ", --sampling "
              << (rs.sampling == render::Sampling::Adaptive ? "adaptive" : "uniform");
            if (rs.sampling == render::Sampling::Adaptive) s << " (d1 " << renderer.d1() << ", d2 " << renderer.d2() << ")";
            s << ", --shadow-grid " << rs.shadowGrid << ", skip " << (rs.skip ? "on" : "off") << ", cell bounds " << (rs.skip && rs.cellBounds ? "on" : "off") << ", jitter "
              << (rs.jitter ? "on" : "off") << ", -cpus " << o.cpus << "\n";
            std::cerr << s.str();
        }
        render::RenderStats st;
        const render::Image img = renderer.render(camera, &st, threaded);

        std::string cmd;
        for (int i = 0; i < argc; ++i) cmd += (i ? " " : "") + std::string(argv[i]);
        exr.attributes = {{"tsvdb/commandLine", cmd},
                          {"tsvdb/model", o.input},
                          {"tsvdb/modelCrc32", hex32(checksum)},
                          {"tsvdb/version", TSVDB_VERSION_STRING}};
        const auto tw = Clock::now();
        render::writeImage(o.output, img, exr);
        const double writeSeconds = std::chrono::duration<double>(Clock::now() - tw).count();
        const double total = std::chrono::duration<double>(Clock::now() - t0).count();
        const double perRay = st.rays ? double(st.samples) / double(st.rays) : 0.0;
        if (o.verbose) {
            std::fprintf(stderr,
                         "%s: read %.3f s, setup %.3f s (%llu active blocks, %llu skipping boxes, %zu shadow grid points, %zu evaluated), "
                         "render %.3f s, write %.3f s, total %.3f s\n"
                         "%s: %llu rays, %.2f samples/ray, %llu evaluations (%.2f M/s; %llu samples bounded below the threshold "
                         "by their cell, not evaluated), %llu Newton solves (%llu iterations, %llu gave up)\n",
                         kProg, readSeconds, st.setupSeconds, (unsigned long long)st.blocks,
                         (unsigned long long)st.visibleBlocks, st.shadowGridPoints, st.shadowGridEvaluated, st.renderSeconds, writeSeconds, total, kProg,
                         (unsigned long long)st.rays, perRay, (unsigned long long)st.evaluations,
                         st.renderSeconds > 0 ? 1e-6 * double(st.evaluations) / st.renderSeconds : 0.0,
                         (unsigned long long)st.boundSkips, (unsigned long long)st.newtonSolves, (unsigned long long)st.newtonIterations,
                         (unsigned long long)st.newtonFailures);
            std::fprintf(stderr,
                         "%s: evaluation bricks: %zu of %zu blocks, %zu summed, %.0f MB (%zu in 16 bits, error <= %.2g%%)\n",
                         kProg, st.fieldBricks, st.fieldBlocks, st.fieldBricksBuilt, 1e-6 * double(st.fieldBytes),
                         st.fieldQuantisedBricks, st.fieldQuantisationError);
        }
        if (!o.statsPath.empty()) {
            std::ostringstream j;
            j << std::setprecision(10) << "{\n  \"model\": \"" << util::jsonEscape(o.input) << "\",\n  \"image\": \""
              << util::jsonEscape(o.output) << "\",\n  \"shading\": \"" << render::shadingName(renderer.choice().shading)
              << "\",\n  \"width\": " << cs.width << ",\n  \"height\": " << cs.height << ",\n  \"rays\": " << st.rays
              << ",\n  \"samples\": " << st.samples << ",\n  \"samples_per_ray\": " << perRay
              << ",\n  \"evaluations\": " << st.evaluations << ",\n  \"bound_skips\": " << st.boundSkips
              << ",\n  \"newton_solves\": " << st.newtonSolves
              << ",\n  \"newton_iterations\": " << st.newtonIterations << ",\n  \"newton_failures\": "
              << st.newtonFailures << ",\n  \"blocks\": " << st.blocks << ",\n  \"skip_boxes\": "
              << st.visibleBlocks << ",\n  \"shadow_grid_points\": " << st.shadowGridPoints
              << ",\n  \"shadow_grid_evaluated\": " << st.shadowGridEvaluated
              << ",\n  \"field_blocks\": " << st.fieldBlocks << ",\n  \"field_bricks\": " << st.fieldBricks
              << ",\n  \"field_bricks_summed\": " << st.fieldBricksBuilt
              << ",\n  \"field_mb\": " << 1e-6 * double(st.fieldBytes)
              << ",\n  \"field_quantised_bricks\": " << st.fieldQuantisedBricks
              << ",\n  \"field_quantisation_error_percent\": " << st.fieldQuantisationError
              << ",\n  \"read_seconds\": " << readSeconds << ",\n  \"setup_seconds\": " << st.setupSeconds
              << ",\n  \"render_seconds\": " << st.renderSeconds << ",\n  \"write_seconds\": " << writeSeconds
              << ",\n  \"seconds\": " << total << ",\n  \"peak_memory_mb\": "
              << double(util::peakResidentBytes()) / (1024.0 * 1024.0) << "\n}\n";
            const std::string s = j.str();
            io::writeFileAtomic(o.statsPath, s.data(), s.size());
        }
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
