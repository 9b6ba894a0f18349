// SPDX-License-Identifier: Apache-2.0
/// @file vdb2ts/main.cc
/// @brief vdb2ts: fit the float, double and vec3 grids of a VDB file with adaptively refined
/// trivariate T-splines and write a .ts model.
///
/// Exit codes: 0 success (also when the tolerance was not reached: that is reported), 1 error
/// (bad input, unwritable output), 2 bad usage.

#include <tsvdb/tsvdb.h>
#include <tsvdb/Exception.h>
#include <tsvdb/Version.h>
#include <tsvdb/util/Json.h>
#include <tsvdb/util/Memory.h>
#include <tsvdb/fit/Fitter.h>
#include <tsvdb/io/TsFile.h>
#include <tsvdb/io/VdbIo.h>

#include "ToolMain.h"

#include <CLI/CLI.hpp>
#include <openvdb/openvdb.h>
#include <tbb/global_control.h>
#include <tbb/task_group.h>

#include <unistd.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <cstdio>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <memory>
#include <optional>
#include <sstream>

using namespace tsvdb;
using util::jsonEscape;
using Clock = std::chrono::steady_clock;

namespace {

const char* kProg = "vdb2ts";

struct Options {
    std::string input, output, errorGrid, statsPath;
    std::vector<std::string> grids;
    fit::FitOptions fit;
    int threads = 0;
    int64_t solveBlock = int64_t(fit::FitOptions().solveBlockSize);
    bool verbose = false, progress = false, skipNonFinite = false;
    std::string voxelMask = "auto"; ///< --voxel-mask: auto, on, off
    std::string materials = "auto"; ///< --materials: auto, on, off
    double materialJump = 0.1;      ///< --material-jump
    std::string concurrent = "auto"; ///< --concurrent-attributes: auto, on, off
    std::string maxMemory;           ///< --max-memory as given (empty: what is available)

    std::string validate() const
    {
        if (!(fit.tolerance > 0.0 && fit.tolerance < 1.0)) return "--tolerance must be in (0, 1)";
        if (!(fit.smoothing >= 0.0 && std::isfinite(fit.smoothing))) return "--smoothing must be a finite number >= 0";
        if (fit.maxIterations < 1) return "--max-iterations must be >= 1";
        auto pow2 = [](int v) { return v >= 1 && (v & (v - 1)) == 0; };
        if (!pow2(fit.initialCell) || fit.initialCell > 4096) return "--initial-cell must be a power of two <= 4096";
        if (fit.minCell < 1) return "--min-cell must be >= 1";
        if (!(fit.solverTolerance > 0.0 && fit.solverTolerance <= 100.0)) return "--solver-tolerance must be in (0, 100]";
        if (!(fit.fitShare > 0.0 && fit.fitShare <= 1.0)) return "--fit-share must be in (0, 1]";
        if (threads < 0) return "--threads must be >= 0";
        if (solveBlock < 0) return "--solve-block must be >= 0";
        if (!(materialJump > 0.0 && materialJump <= 1.0)) return "--material-jump must be in (0, 1]";
        return {};
    }
    void print(std::ostream& o) const
    {
        o << kProg << ": settings: tolerance " << fit.tolerance << ", smoothing " << fit.smoothing
          << ", max-iterations " << fit.maxIterations << ", initial-cell " << fit.initialCell << ", min-cell "
          << fit.minCell << ", threads " << (threads ? std::to_string(threads) : std::string("all"))
          << ", skip-nonfinite " << (skipNonFinite ? "yes" : "no") << ", voxel mask " << voxelMask
          << ", materials " << materials << " (jump " << materialJump << " of the range)"
          << ", solver tolerance " << fit.solverTolerance
          << " of the tolerance, local refinement " << (fit.localRefinement ? "yes" : "no") << ", band widening "
          << (fit.localRefinement && fit.widenFinestBands ? "yes" : "no") << ", unsampled control points "
          << (fit.holdUnsampledAnchors ? "held" : "solved") << ", local rings "
          << fit.localRings << ", solve block "
          << (fit.solveBlockSize ? std::to_string(fit.solveBlockSize) : std::string("unlimited"))
          << ", concurrent attributes " << concurrent << ", max memory "
          << (fit.maxMemoryBytes ? util::formatBytes(fit.maxMemoryBytes) : std::string("unknown"))
          << (maxMemory.empty() ? " (available at start)" : "") << ", coding "
          << (fit.quantise ? "quantised (fit share " + std::to_string(fit.fitShare) + " of the tolerance)"
                           : std::string("lossless"))
          << "\n";
    }
};

double peakMemoryMB() { return double(util::peakResidentBytes()) / (1024.0 * 1024.0); }


/// |model - data| (max over channels) at every sample of @a src, and the mask of voxels above
/// 1% of range.
void errorGrids(const model::TSplineVolume& m, size_t attr, const fit::SampleSource& src, double range,
                openvdb::GridPtrVec& out)
{
    const model::Attribute& a = m.attribute(attr);
    const openvdb::math::Transform::Ptr xform = m.transform();
    openvdb::FloatGrid::Ptr err = openvdb::FloatGrid::create(0.0f);
    openvdb::BoolGrid::Ptr mask = openvdb::BoolGrid::create(false);
    err->setName(a.name() + "_error");
    mask->setName(a.name() + "_error_mask");
    err->setTransform(xform->copy());
    mask->setTransform(xform->copy());
    err->setGridClass(openvdb::GRID_FOG_VOLUME);
    auto ea = err->getAccessor();
    auto ma = mask->getAccessor();
    auto cur = src.cursor();
    const int ch = src.channels();
    double v[3];
    for (const auto& box : src.regions()) {
        std::vector<openvdb::Vec3d> pts;
        std::vector<double> q;
        for (auto it = box.beginZYX(); it; ++it)
            if (cur->at(*it, v)) {
                pts.push_back((*it).asVec3d());
                q.insert(q.end(), v, v + ch);
            }
        std::vector<model::EvalResult> r(pts.size());
        m.evalIndexBatch(attr, pts.data(), pts.size(), 0, r.data(), /*masked=*/true, /*threaded=*/false);
        for (size_t i = 0; i < pts.size(); ++i) {
            double e = 0.0;
            for (int c = 0; c < ch; ++c) e = std::max(e, std::abs(r[i].value[c] - q[i * size_t(ch) + size_t(c)]));
            const openvdb::Coord ijk = openvdb::Coord::round(pts[i]);
            ea.setValue(ijk, float(e));
            if (e > 0.01 * range) ma.setValue(ijk, true);
        }
    }
    out.push_back(err);
    out.push_back(mask);
}

} // namespace

int main(int argc, char** argv)
{
    Options o;
    CLI::App app{"vdb2ts: fit VDB grids with adaptive trivariate T-splines (least squares + thin-plate "
                 "smoothing + local refinement) and write a .ts model",
                 kProg};
    app.add_option("input", o.input, "input .vdb file")->required();
    app.add_option("output", o.output, "output .ts model")->required();
    app.add_option("--grids", o.grids, "grids to fit (default: every float, double and vec3s grid)")->delimiter(',');
    app.add_option("--tolerance", o.fit.tolerance, "target max error, fraction of each attribute's value range")
        ->capture_default_str();
    app.add_option("--smoothing", o.fit.smoothing,
                   "thin-plate weight sigma per unit voxel volume, against squared error per voxel "
                   "(independent of voxel count and cell size)")
        ->capture_default_str();
    app.add_option("--max-iterations", o.fit.maxIterations, "fit + refine rounds")->capture_default_str();
    app.add_option("--initial-cell", o.fit.initialCell, "initial cell edge in voxels (power of two)")->capture_default_str();
    app.add_option("--min-cell", o.fit.minCell, "smallest cell edge refinement may reach, in voxels")->capture_default_str();
    app.add_flag("!--no-local-refinement", o.fit.localRefinement,
                 "start from the initial lattice instead of refining first where the data are not "
                 "locally smooth at the cell's scale");
    app.add_flag("!--no-band-widening", o.fit.widenFinestBands,
                 "after the local refinement, do not split the cells of twice the smallest edge that touch "
                 "the smallest cells (the split saves a refinement round and, quantised, bits)");
    app.add_flag("!--solve-unsampled", o.fit.holdUnsampledAnchors,
                 "also solve for the control points whose support holds no sample (the thin-plate term "
                 "alone then extends the data smoothly there, at the cost of CG's slowest modes) instead of "
                 "holding them at the background");
    app.add_option("--local-rings", o.fit.localRings,
                   "after a refinement re-solve the changed anchors and this many rings of neighbours "
                   "(0: re-solve every anchor)")
        ->capture_default_str()
        ->check(CLI::Range(0, 16));
    app.add_option("--solver-tolerance", o.fit.solverTolerance,
                   "CG stops when its estimated largest control-value change still to come is below this "
                   "fraction of the tolerance")
        ->capture_default_str();
    app.add_option("--solve-block", o.solveBlock,
                   "solves over more control points than this sweep over spatial blocks of about this many, "
                   "which bounds memory (about 2 KB each; 0: no limit, faster where memory allows)")
        ->capture_default_str();
    app.add_option("--concurrent-attributes", o.concurrent,
                   "fit the grids at the same time: faster on few cores (one fit's serial steps overlap the "
                   "others' parallel ones), but holds all their systems at once. auto: when the voxels of their "
                   "active leaves and tiles total at most twice --solve-block (always with --solve-block 0)")
        ->capture_default_str()
        ->check(CLI::IsMember({"auto", "on", "off"}));
    bool lossless = false;
    app.add_flag("--lossless", lossless,
                 "store the control values as solved (32-bit floats) instead of quantised and entropy-coded");
    app.add_option("--fit-share", o.fit.fitShare,
                   "compact coding: the fit aims for this fraction of --tolerance; the quantisation step takes the "
                   "rest (at least), searched so that the stored model stays within --tolerance")
        ->capture_default_str();
    app.add_option("--error-grid", o.errorGrid, "write per-voxel |error| grids and >1%-of-range masks to this .vdb");
    app.add_option("--stats", o.statsPath, "write fit statistics as JSON");
    app.add_option("--max-memory", o.maxMemory,
                   "refuse, before allocating it, a solve that would take vdb2ts past this size, e.g. 4G or 512M "
                   "(default: the memory available at start plus what vdb2ts holds then)");
    app.add_option("--threads", o.threads, "worker threads (0 = all cores)")->capture_default_str();
    app.add_flag("--skip-nonfinite", o.skipNonFinite, "treat NaN/Inf voxels as missing instead of rejecting the file");
    app.add_option("--voxel-mask", o.voxelMask,
                   "keep the active voxels as a mask, the model being the background elsewhere as the source is, "
                   "and fit them only (on); or fit the inactive voxels of active leaves as samples at the "
                   "background (off); auto: on where the active region ends in a step (a crop, a hard mask)")
        ->check(CLI::IsMember({"auto", "on", "off"}))
        ->capture_default_str();
    app.add_option("--materials", o.materials,
                   "split the volume into materials (connected regions without a step of --material-jump between "
                   "neighbours in any grid) and fit each on its own, so that the steps between them cost no control "
                   "points (on); auto: where such regions hold nearly every voxel (a heterogeneous object of "
                   "distinct materials, not a fog ramp or an MRI)")
        ->check(CLI::IsMember({"auto", "on", "off"}))
        ->capture_default_str();
    app.add_option("--material-jump", o.materialJump,
                   "a step between neighbouring voxels that separates materials, as a fraction of the value range")
        ->capture_default_str();
    app.add_flag("--progress", o.progress, "report each iteration on stderr (default when stderr is a terminal)");
    app.add_flag("-v,--verbose", o.verbose, "print the effective settings and timings");
    app.set_version_flag("--version", std::string("vdb2ts ") + TSVDB_VERSION_STRING + " (library " +
                                          libraryVersion() + ", OpenVDB " + openvdb::getLibraryVersionString() + ")");
    if (const int rc = tool::parse(app, argc, argv, kProg); rc >= 0) return rc;
    if (const int rc = tool::refuseOverwritingInputs(
            kProg, {{"input", o.input}},
            {{"output", o.output}, {"--error-grid", o.errorGrid}, {"--stats", o.statsPath}});
        rc >= 0)
        return rc;
    if (const std::string err = o.validate(); !err.empty()) {
        std::cerr << kProg << ": " << err << "\n";
        return tool::kUsageError;
    }
    o.fit.solveBlockSize = size_t(o.solveBlock);
    o.fit.quantise = !lossless;
    try {
        o.fit.maxMemoryBytes = o.maxMemory.empty() ? util::availableMemoryBytes() + util::residentBytes()
                                                   : util::parseMemorySize(o.maxMemory, "--max-memory");
    } catch (const Exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return tool::kUsageError;
    }

    try {
        const auto t0 = Clock::now();
        const auto threads = tool::limitThreads(o.threads);
        if (o.verbose) o.print(std::cerr);
        const bool progress = o.progress || o.verbose || ::isatty(2);

        const openvdb::GridPtrVec all = io::readVdbGrids(o.input);
        openvdb::GridPtrVec grids;
        if (!o.grids.empty()) {
            for (const auto& name : o.grids) {
                grids.push_back(io::findGrid(all, name, o.input)); // fitGrids checks the type
            }
        } else {
            for (const auto& g : all)
                if (g && fit::fittableChannels(*g)) grids.push_back(g);
            if (grids.empty()) throw ValueError(o.input + ": no float, double or vec3s grid to fit");
        }
        FitOptions fo;
        static_cast<fit::FitOptions&>(fo) = o.fit;
        fo.skipNonFinite = o.skipNonFinite;
        fo.voxelMask = o.voxelMask == "on"    ? FitOptions::VoxelMask::On
                       : o.voxelMask == "off" ? FitOptions::VoxelMask::Off
                                              : FitOptions::VoxelMask::Auto;
        fo.materials = o.materials == "on"    ? FitOptions::Materials::On
                       : o.materials == "off" ? FitOptions::Materials::Off
                                              : FitOptions::Materials::Auto;
        fo.materialOptions.jump = o.materialJump;
        fo.concurrency = o.concurrent == "on"    ? FitOptions::Concurrency::Together
                         : o.concurrent == "off" ? FitOptions::Concurrency::OneAtATime
                                                 : FitOptions::Concurrency::Auto;
        if (progress)
            fo.progress = [](const std::string& name, int it, const model::IterationStats& s) {
                std::fprintf(stderr, "%s: %s: iteration %d: %llu control points, max error %.3f%%, mean %.4f%%, %.2f s\n",
                             kProg, name.c_str(), it, (unsigned long long)s.controlPoints, 100 * s.maxError,
                             100 * s.meanError, s.seconds);
            };
        if (o.verbose)
            fo.log = [](const std::string& name, const std::string& line) {
                if (name.empty()) std::fprintf(stderr, "%s: %s\n", kProg, line.c_str());
                else std::fprintf(stderr, "%s: %s: %s\n", kProg, name.c_str(), line.c_str());
            };
        model::TSplineVolume m = [&] {
            try {
                return fitGrids(grids, fo);
            } catch (const ValueError& e) {
                throw ValueError(o.input + ": " + e.what()); // name the file
            }
        }();
        openvdb::GridPtrVec errGrids;
        if (!o.errorGrid.empty())
            for (size_t i = 0; i < grids.size(); ++i) {
                // The fit's samples: with a voxel mask, not the masked voxels (the model is the
                // background there, as the source is).
                std::unique_ptr<fit::SampleSource> src = fit::makeGridSource(grids[i], m.activeBlocks().voxelMask()),
                                                   finite;
                if (o.skipNonFinite) finite = fit::skipNonFinite(*src);
                const fit::SampleSource& s = finite ? *finite : *src;
                errorGrids(m, i, s, fit::sampleStats(s, fit::gridBackground(*grids[i])).range(), errGrids);
            }
        const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();

        std::string cmd;
        for (int i = 0; i < argc; ++i) cmd += (i ? " " : "") + std::string(argv[i]);
        m.setMeta("command", cmd);
        m.setMeta("source", o.input);
        m.setMeta("fit_seconds", std::to_string(seconds));
        const auto tw = Clock::now();
        io::writeModel(m, o.output);
        if (!o.errorGrid.empty()) io::writeVdbGrids(o.errorGrid, openvdb::GridCPtrVec(errGrids.begin(), errGrids.end()));

        // Summary in the form of the thesis's Table 1.
        std::ostringstream tab;
        tab << std::left << std::setw(20) << "attribute" << std::right << std::setw(12) << "samples" << std::setw(16)
            << "control pts" << std::setw(10) << "cp/vox" << std::setw(11) << "max err" << std::setw(11) << "mean err"
            << std::setw(12) << "RMSE" << std::setw(7) << "iters" << std::setw(10) << "seconds" << "\n";
        bool allReached = true;
        for (size_t i = 0; i < m.attributeCount(); ++i) {
            const auto s = m.fitStats(i);
            allReached = allReached && s.toleranceReached;
            tab << std::left << std::setw(20) << m.attribute(i).name() << std::right << std::setw(12) << s.sampleCount
                << std::setw(16) << s.controlPoints << std::setw(10) << std::fixed << std::setprecision(4)
                << double(s.controlPoints) / double(std::max<uint64_t>(1, s.sampleCount)) << std::setw(10)
                << std::setprecision(3) << 100 * s.maxError << "%" << std::setw(10) << std::setprecision(4)
                << 100 * s.meanError << "%" << std::setw(12) << std::setprecision(6) << std::defaultfloat << s.rmse
                << std::setw(7) << s.iterations.size() << std::setw(10) << std::fixed << std::setprecision(2)
                << s.seconds << std::defaultfloat << "\n";
        }
        const double fileBytes = double(std::filesystem::file_size(o.output));
        tab << "model " << o.output << ": " << size_t(fileBytes) << " bytes, "
            << std::setprecision(4) << 8.0 * fileBytes / double(std::max<uint64_t>(1, m.activeVoxelCount()))
            << " bits per active voxel\n";
        for (size_t i = 0; i < m.attributeCount(); ++i) {
            const auto& a = m.attribute(i);
            const auto s = m.fitStats(i);
            // A model of materials quantises each part with a step of its own.
            double lo = a.quantisationStep(), hi = lo;
            for (size_t k = 1; k < m.partCount(); ++k) {
                lo = std::min(lo, m.part(i, k).quantisationStep());
                hi = std::max(hi, m.part(i, k).quantisationStep());
            }
            const double pct = 100.0 / std::max(1e-300, s.valueMax - s.valueMin);
            if (lo > 0.0) {
                tab << "  " << a.name() << ": control values quantised with step " << std::setprecision(4) << lo * pct;
                if (hi > lo) tab << "-" << hi * pct;
                tab << "% of the range" << (m.partCount() > 1 ? " (one per material)" : "")
                    << "; the errors above are the stored model's\n";
            }
        }
        for (size_t i = 0; i < m.attributeCount(); ++i) {
            const auto s = m.fitStats(i);
            if (!s.toleranceReached)
                tab << "TOLERANCE NOT REACHED for '" << m.attribute(i).name() << "': max error "
                    << std::setprecision(4) << 100 * s.maxError << "% > " << 100 * s.tolerance
                    << "% (raise --max-iterations, lower --min-cell or --smoothing); the best model was written\n";
        }
        std::cout << tab.str();

        if (!o.statsPath.empty()) {
            std::ostringstream js;
            js << std::setprecision(10) << "{\n  \"input\": \"" << jsonEscape(o.input) << "\",\n  \"output\": \""
               << jsonEscape(o.output) << "\",\n  \"tolerance_reached\": " << (allReached ? "true" : "false")
               << ",\n  \"seconds\": " << seconds << ",\n  \"peak_memory_mb\": " << peakMemoryMB()
               << ",\n  \"file_bytes\": " << size_t(fileBytes) << ",\n  \"active_voxels\": " << m.activeVoxelCount()
               << ",\n  \"materials\": " << m.activeBlocks().materialCount()
               << ",\n  \"attributes\": [";
            for (size_t i = 0; i < m.attributeCount(); ++i) {
                const auto s = m.fitStats(i);
                js << (i ? "," : "") << "\n    {\"name\": \"" << jsonEscape(m.attribute(i).name()) << "\", \"type\": \""
                   << model::typeName(m.attribute(i).type()) << "\", \"samples\": " << s.sampleCount
                   << ", \"value_min\": " << s.valueMin << ", \"value_max\": " << s.valueMax
                   << ", \"control_points\": " << s.controlPoints << ", \"max_error_pct\": " << 100 * s.maxError
                   << ", \"mean_error_pct\": " << 100 * s.meanError << ", \"rmse\": " << s.rmse
                   << ", \"tolerance_pct\": " << 100 * s.tolerance << ", \"tolerance_reached\": "
                   << (s.toleranceReached ? "true" : "false") << ", \"coding\": \""
                   << (m.attribute(i).quantisationStep() > 0.0 ? "quantised" : "lossless")
                   << "\", \"quantisation_step\": " << m.attribute(i).quantisationStep()
                   << ", \"seconds\": " << s.seconds << ", \"iterations\": [";
                for (size_t k = 0; k < s.iterations.size(); ++k) {
                    const auto& it = s.iterations[k];
                    js << (k ? ", " : "") << "{\"control_points\": " << it.controlPoints << ", \"max_error_pct\": "
                       << 100 * it.maxError << ", \"mean_error_pct\": " << 100 * it.meanError
                       << ", \"seconds\": " << it.seconds << "}";
                }
                js << "]}";
            }
            js << "\n  ]\n}\n";
            const std::string text = js.str();
            io::writeFileAtomic(o.statsPath, text.data(), text.size());
        }
        if (o.verbose)
            std::fprintf(stderr, "%s: fit %.2f s, write %.2f s, peak memory %.0f MB\n", kProg, seconds,
                         std::chrono::duration<double>(Clock::now() - tw).count(), peakMemoryMB());
    } catch (const ResourceError& e) {
        std::cerr << kProg << ": " << o.input << ": " << e.what() << " (lower --solve-block or raise --max-memory)\n";
        return 1;
    } catch (const std::exception& e) {
        std::cerr << kProg << ": " << e.what() << "\n";
        return 1;
    }
    return 0;
}
