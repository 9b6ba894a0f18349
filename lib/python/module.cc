// SPDX-License-Identifier: Apache-2.0
/// @file module.cc
/// @brief tsvdb._core: the Python bindings under the tsvdb package (lib/python/tsvdb). The
/// package's __init__.py gives the documented signatures; this module does the work with the
/// GIL released, in a TBB arena of the requested thread count.
#include <tsvdb/tsvdb.h>

#include <openvdb/tools/Dense.h>

#include <pybind11/functional.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <atomic>
#include <cmath>
#include <memory>
#include <optional>

namespace py = pybind11;
using namespace tsvdb;
using openvdb::Vec3d;

namespace {

/// A model and, when it was read from a file, what the file holds (for info()).
struct PyModel {
    std::shared_ptr<TSplineVolume> model;
    std::optional<io::ModelFileInfo> file;
};

template <typename F> auto inArena(int threads, F&& f)
{
    if (threads < 0) throw ValueError("threads must be >= 0 (0: every core)");
    tbb::task_arena arena(threads > 0 ? threads : tbb::task_arena::automatic);
    return arena.execute(std::forward<F>(f));
}

/// Fit options from the keyword arguments of tsvdb.fit, with Ctrl-C as cancellation and the
/// Python progress callable (called with the GIL held).
struct PyFitSettings {
    double tolerance = 0.01, smoothing = -1.0;
    bool lossless = false, skipNonFinite = false;
    int maxIterations = 0, minCell = 0, threads = 0;
    std::string voxelMask = "auto", materials = "auto";
    py::object progress;
};

FitOptions fitOptions(const PyFitSettings& s, std::atomic<bool>& interrupted)
{
    FitOptions o;
    if (!(s.tolerance > 0.0 && s.tolerance < 1.0)) throw ValueError("tolerance must be in (0, 1)");
    o.tolerance = s.tolerance;
    if (s.smoothing >= 0.0) o.smoothing = s.smoothing;
    if (s.maxIterations > 0) o.maxIterations = s.maxIterations;
    if (s.minCell > 0) o.minCell = s.minCell;
    o.quantise = !s.lossless;
    o.skipNonFinite = s.skipNonFinite;
    if (s.voxelMask == "auto") o.voxelMask = FitOptions::VoxelMask::Auto;
    else if (s.voxelMask == "on") o.voxelMask = FitOptions::VoxelMask::On;
    else if (s.voxelMask == "off") o.voxelMask = FitOptions::VoxelMask::Off;
    else throw ValueError("voxel_mask must be 'auto', 'on' or 'off', got '" + s.voxelMask + "'");
    if (s.materials == "auto") o.materials = FitOptions::Materials::Auto;
    else if (s.materials == "on") o.materials = FitOptions::Materials::On;
    else if (s.materials == "off") o.materials = FitOptions::Materials::Off;
    else throw ValueError("materials must be 'auto', 'on' or 'off', got '" + s.materials + "'");
    if (!s.progress.is_none()) {
        py::object cb = s.progress;
        o.progress = [cb](const std::string& grid, int it, const model::IterationStats& st) {
            py::gil_scoped_acquire gil;
            py::dict d;
            d["iteration"] = it;
            d["control_points"] = st.controlPoints;
            d["max_error"] = st.maxError;
            d["mean_error"] = st.meanError;
            d["seconds"] = st.seconds;
            cb(grid, d);
        };
    }
    o.cancel = [&interrupted] {
        if (interrupted) return true;
        py::gil_scoped_acquire gil;
        if (PyErr_CheckSignals() != 0) interrupted = true; // the exception stays set for Python
        return bool(interrupted);
    };
    return o;
}

PyModel runFit(const openvdb::GridCPtrVec& grids, const PyFitSettings& s)
{
    std::atomic<bool> interrupted{false};
    const FitOptions o = fitOptions(s, interrupted);
    PyModel out;
    try {
        py::gil_scoped_release release;
        out.model = std::make_shared<TSplineVolume>(inArena(s.threads, [&] { return fitGrids(grids, o); }));
    } catch (const Cancelled&) {
        if (interrupted && PyErr_Occurred()) throw py::error_already_set();
        throw;
    }
    return out;
}

template <typename T, int C>
openvdb::GridBase::Ptr gridFromArray(const py::array& arr,
                                     const openvdb::math::Transform::Ptr& xform, const std::vector<double>& background,
                                     double activeTolerance)
{
    using GridT = std::conditional_t<C == 3, openvdb::Vec3SGrid, std::conditional_t<std::is_same_v<T, double>, openvdb::DoubleGrid, openvdb::FloatGrid>>;
    using ValueT = typename GridT::ValueType;
    const auto a = py::array_t<T, py::array::c_style | py::array::forcecast>::ensure(arr);
    if (!a) throw ValueError("the array could not be read as a contiguous float array");
    const openvdb::CoordBBox bbox(openvdb::Coord(0), openvdb::Coord(int32_t(a.shape(0)) - 1, int32_t(a.shape(1)) - 1,
                                                                    int32_t(a.shape(2)) - 1));
    ValueT bg, tol;
    if constexpr (C == 3) {
        bg = ValueT(float(background[0]), float(background[1]), float(background[2]));
        tol = ValueT(float(activeTolerance));
    } else {
        bg = ValueT(background[0]);
        tol = ValueT(activeTolerance);
    }
    typename GridT::Ptr g = GridT::create(bg);
    // Numpy's C order [x][y][z] is OpenVDB's LayoutZYX (z fastest); copyFromDense only reads.
    openvdb::tools::Dense<ValueT, openvdb::tools::LayoutZYX> dense(
        bbox, reinterpret_cast<ValueT*>(const_cast<T*>(a.data())));
    openvdb::tools::copyFromDense(dense, *g, tol);
    // copyFromDense's tolerance test makes NaN voxels inactive background samples; keep them as
    // active NaN/Inf voxels instead, so that the fit refuses them or, with skip_nonfinite,
    // drops them as samples, as vdb2ts does with a grid that holds them.
    const T* v = a.data();
    const size_t ny = size_t(a.shape(1)), nz = size_t(a.shape(2)), n = size_t(a.shape(0)) * ny * nz;
    auto acc = g->getAccessor();
    for (size_t i = 0; i < n; ++i) {
        bool finite = true;
        for (int c = 0; c < C; ++c) finite = finite && std::isfinite(v[i * size_t(C) + size_t(c)]);
        if (finite) continue;
        ValueT val;
        if constexpr (C == 3) val = ValueT(float(v[3 * i]), float(v[3 * i + 1]), float(v[3 * i + 2]));
        else val = ValueT(v[i]);
        acc.setValueOn(openvdb::Coord(int32_t(i / (ny * nz)), int32_t((i / nz) % ny), int32_t(i % nz)), val);
    }
    g->setTransform(xform);
    return g;
}

py::array_t<double> sampleImpl(const PyModel& pm, py::array_t<double, py::array::c_style | py::array::forcecast> pts,
                               const std::string& attribute, bool world, bool masked, bool gradient, int threads)
{
    const TSplineVolume& m = *pm.model;
    if (pts.ndim() != 2 || pts.shape(1) != 3) throw ValueError("points must be an (N, 3) array");
    const size_t ai = m.attributeIndex(attribute);
    const int ch = m.attribute(ai).channels();
    if (gradient && ch != 1)
        throw ValueError("attribute '" + attribute + "' has 3 channels: gradients are of scalar attributes");
    const size_t n = size_t(pts.shape(0));
    py::array_t<double> out = (gradient || ch == 3) ? py::array_t<double>({py::ssize_t(n), py::ssize_t(3)})
                                                    : py::array_t<double>(py::ssize_t(n));
    const Vec3d* p = reinterpret_cast<const Vec3d*>(pts.data());
    double* o = out.mutable_data();
    {
        py::gil_scoped_release release;
        inArena(threads, [&] {
            const auto run = [&](auto proto) {
                tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 4096), [&](const tbb::blocked_range<size_t>& r) {
                    auto s = proto; // per-task scratch
                    using S = decltype(s);
                    const size_t b = r.begin(), k = r.size();
                    if constexpr (S::kIsVector) {
                        auto* v = reinterpret_cast<openvdb::Vec3d*>(o) + b;
                        world ? s.wsSample(p + b, k, v) : s.isSample(p + b, k, v);
                    } else if (gradient) {
                        auto* gr = reinterpret_cast<openvdb::Vec3d*>(o) + b;
                        world ? s.wsGradient(p + b, k, gr) : s.isGradient(p + b, k, gr);
                    } else {
                        world ? s.wsSample(p + b, k, o + b) : s.isSample(p + b, k, o + b);
                    }
                });
            };
            if (ch == 3) run(ModelSampler<openvdb::Vec3d>(m, ai, masked));
            else run(ModelSampler<double>(m, ai, masked));
        });
    }
    return out;
}

std::string defaultAttribute(const TSplineVolume& m, const std::optional<std::string>& a)
{
    if (a) return *a;
    if (m.attributeCount() == 0) throw LookupError("the model has no attribute");
    return m.attribute(0).name();
}

Vec3d vec3(const std::vector<double>& v, const char* what)
{
    if (v.size() != 3) throw ValueError(std::string(what) + " must have 3 components");
    return Vec3d(v[0], v[1], v[2]);
}

} // namespace

PYBIND11_MODULE(_core, mod)
{
    mod.doc() = "tsvdb's compiled core; use the tsvdb package.";
    openvdb::initialize();

    // C++ exceptions as Python ones, with the C++ message.
    py::register_exception_translator([](std::exception_ptr p) {
        try {
            if (p) std::rethrow_exception(p);
        } catch (const LookupError& e) {
            PyErr_SetString(PyExc_KeyError, e.what());
        } catch (const IoError& e) {
            PyErr_SetString(PyExc_OSError, e.what());
        } catch (const ResourceError& e) {
            PyErr_SetString(PyExc_MemoryError, e.what());
        } catch (const Cancelled& e) {
            PyErr_SetString(PyExc_KeyboardInterrupt, e.what());
        } catch (const ValueError& e) {
            PyErr_SetString(PyExc_ValueError, e.what());
        } catch (const FormatError& e) {
            PyErr_SetString(PyExc_ValueError, e.what());
        } catch (const Exception& e) {
            PyErr_SetString(PyExc_RuntimeError, e.what());
        }
    });

    mod.attr("__version__") = TSVDB_VERSION_STRING;

    py::class_<PyFitSettings>(mod, "FitSettings")
        .def(py::init<>())
        .def_readwrite("tolerance", &PyFitSettings::tolerance)
        .def_readwrite("smoothing", &PyFitSettings::smoothing)
        .def_readwrite("lossless", &PyFitSettings::lossless)
        .def_readwrite("skip_nonfinite", &PyFitSettings::skipNonFinite)
        .def_readwrite("max_iterations", &PyFitSettings::maxIterations)
        .def_readwrite("min_cell", &PyFitSettings::minCell)
        .def_readwrite("threads", &PyFitSettings::threads)
        .def_readwrite("voxel_mask", &PyFitSettings::voxelMask)
        .def_readwrite("materials", &PyFitSettings::materials)
        .def_readwrite("progress", &PyFitSettings::progress);

    py::class_<PyModel>(mod, "Model")
        .def_property_readonly("attributes",
                               [](const PyModel& pm) {
                                   std::vector<std::string> names;
                                   for (size_t i = 0; i < pm.model->attributeCount(); ++i)
                                       names.push_back(pm.model->attribute(i).name());
                                   return names;
                               })
        .def("channels", [](const PyModel& pm, const std::string& a) {
            return pm.model->attribute(pm.model->attributeIndex(a)).channels();
        })
        .def("sample",
             [](const PyModel& pm, py::array_t<double, py::array::c_style | py::array::forcecast> pts,
                std::optional<std::string> attribute, bool world, bool masked, int threads) {
                 return sampleImpl(pm, pts, defaultAttribute(*pm.model, attribute), world, masked, false, threads);
             },
             py::arg("points"), py::arg("attribute") = py::none(), py::arg("world") = true, py::arg("masked") = true,
             py::arg("threads") = 0)
        .def("gradient",
             [](const PyModel& pm, py::array_t<double, py::array::c_style | py::array::forcecast> pts,
                std::optional<std::string> attribute, bool world, bool masked, int threads) {
                 return sampleImpl(pm, pts, defaultAttribute(*pm.model, attribute), world, masked, true, threads);
             },
             py::arg("points"), py::arg("attribute") = py::none(), py::arg("world") = true, py::arg("masked") = true,
             py::arg("threads") = 0)
        .def("info_json",
             [](const PyModel& pm) { return io::modelInfoJson(*pm.model, pm.file ? &*pm.file : nullptr); })
        .def("write", [](const PyModel& pm, const std::string& path) {
            for (size_t i = 0; i < pm.model->attributeCount(); ++i)
                if (pm.model->attribute(i).isEvaluationOnly())
                    throw ValueError("the model was read with evaluation_only=True and holds no control values: "
                                     "read it again without evaluation_only to write it");
            py::gil_scoped_release release;
            write(*pm.model, path);
        });

    mod.def("fit_array",
            [](py::array a, std::vector<double> voxelSize, std::vector<double> origin, const std::string& name,
               std::vector<double> background, double activeTolerance, const PyFitSettings& s) {
                if (voxelSize.size() == 1) voxelSize.assign(3, voxelSize[0]);
                const Vec3d vs = vec3(voxelSize, "voxel_size"), org = vec3(origin, "origin");
                if (!(vs[0] > 0 && vs[1] > 0 && vs[2] > 0)) throw ValueError("voxel_size must be positive");
                openvdb::math::Transform::Ptr xf = openvdb::math::Transform::createLinearTransform(1.0);
                xf->preScale(vs);
                xf->postTranslate(org);
                const bool vector = a.ndim() == 4;
                if (!(a.ndim() == 3 || (vector && a.shape(3) == 3)))
                    throw ValueError("the array must be 3-D (X, Y, Z), or 4-D (X, Y, Z, 3) for a colour");
                for (int d = 0; d < 3; ++d)
                    if (a.shape(d) < 1 || a.shape(d) > (1 << 20)) throw ValueError("array extents must be in [1, 2^20]");
                if (background.size() == 1 && vector) background.assign(3, background[0]);
                if (background.size() != (vector ? 3u : 1u))
                    throw ValueError(vector ? "background must be a number or 3 numbers" : "background must be a number");
                if (!(activeTolerance >= 0.0)) throw ValueError("active_tolerance must be >= 0");
                openvdb::GridBase::Ptr g;
                if (vector) g = gridFromArray<float, 3>(a, xf, background, activeTolerance);
                else if (py::isinstance<py::array_t<double>>(a))
                    g = gridFromArray<double, 1>(a, xf, background, activeTolerance);
                else g = gridFromArray<float, 1>(a, xf, background, activeTolerance);
                g->setName(name);
                if (g->activeVoxelCount() == 0)
                    throw ValueError("the array holds only the background value: nothing to fit");
                return runFit({g}, s);
            });

    mod.def("fit_file", [](const std::string& path, const std::vector<std::string>& names, const PyFitSettings& s) {
        const openvdb::GridPtrVec all = io::readVdbGrids(path);
        openvdb::GridCPtrVec grids;
        for (const auto& n : names) grids.push_back(io::findGrid(all, n, path));
        return runFit(grids, s);
    });

    mod.def("read", [](const std::string& path, bool lazy, bool evaluationOnly) {
        py::gil_scoped_release release;
        PyModel pm;
        const std::vector<uint8_t> bytes = io::readFileBytes(path);
        io::ModelFileInfo fi;
        fi.path = path;
        fi.formatVersion = io::formatVersion(bytes.data(), bytes.size(), path);
        fi.bytes = bytes.size();
        io::ReadOptions ro;
        ro.layout = &fi.layout;
        ro.extraction = evaluationOnly ? model::Extraction::Bricks : lazy ? model::Extraction::Lazy : model::Extraction::Eager;
        ro.evaluationOnly = evaluationOnly;
        pm.model = std::make_shared<TSplineVolume>(io::deserializeModel(bytes.data(), bytes.size(), path, ro));
        pm.file = std::move(fi);
        return pm;
    });

    mod.def("render",
            [](const PyModel& pm, int width, int height, const std::string& shading, std::optional<std::string> attribute,
               std::optional<std::string> color, bool frame, std::optional<std::vector<double>> translate,
               std::optional<std::vector<double>> rotate, std::optional<std::vector<double>> lookat, double fov,
               double step, const std::string& sampling, std::vector<double> background, int threads,
               std::optional<double> isovalue) {
                RenderOptions ro;
                if (width < 1 || height < 1 || width > 65536 || height > 65536)
                    throw ValueError("width and height must be in [1, 65536]");
                ro.camera.width = width;
                ro.camera.height = height;
                if (shading == "auto") ro.settings.shading = render::Shading::Auto;
                else if (shading == "emission") ro.settings.shading = render::Shading::Emission;
                else if (shading == "scatter") ro.settings.shading = render::Shading::Scatter;
                else if (shading == "surface") ro.settings.shading = render::Shading::Surface;
                else throw ValueError("shading must be 'auto', 'emission', 'scatter' or 'surface', got '" + shading + "'");
                if (isovalue) ro.settings.isovalue = *isovalue;
                if (attribute) ro.settings.attribute = *attribute;
                if (color) ro.settings.color = *color;
                ro.frame = frame;
                if (translate) ro.camera.translate = vec3(*translate, "translate");
                if (rotate) {
                    ro.camera.rotate = vec3(*rotate, "rotate");
                    ro.aimAtCentre = false;
                }
                if (lookat) {
                    ro.camera.lookat = true;
                    ro.camera.target = vec3(*lookat, "lookat");
                }
                if (fov > 0.0) {
                    if (!(fov < 180.0)) throw ValueError("fov must be in (0, 180) degrees");
                    ro.camera.focal = render::CameraSettings::fovToFocal(fov, ro.camera.aperture);
                }
                ro.settings.step = step;
                if (sampling == "uniform") ro.settings.sampling = render::Sampling::Uniform;
                else if (sampling == "adaptive") ro.settings.sampling = render::Sampling::Adaptive;
                else throw ValueError("sampling must be 'uniform' or 'adaptive', got '" + sampling + "'");
                if (background.size() != 4) throw ValueError("background must be 4 numbers (premultiplied RGBA)");
                for (int c = 0; c < 4; ++c) ro.settings.background[size_t(c)] = background[size_t(c)];
                std::atomic<bool> interrupted{false};
                ro.settings.cancel = [&interrupted] {
                    if (interrupted) return true;
                    py::gil_scoped_acquire gil;
                    if (PyErr_CheckSignals() != 0) interrupted = true;
                    return bool(interrupted);
                };
                render::Image img;
                try {
                    py::gil_scoped_release release;
                    img = inArena(threads, [&] { return renderImage(*pm.model, ro); });
                } catch (const Cancelled&) {
                    if (interrupted && PyErr_Occurred()) throw py::error_already_set();
                    throw;
                }
                py::array_t<float> out({py::ssize_t(img.height()), py::ssize_t(img.width()), py::ssize_t(4)});
                std::copy(img.rgba.begin(), img.rgba.end(), out.mutable_data());
                return out;
            },
            py::arg("model"), py::arg("width"), py::arg("height"), py::arg("shading"), py::arg("attribute"),
            py::arg("color"), py::arg("frame"), py::arg("translate"), py::arg("rotate"), py::arg("lookat"),
            py::arg("fov"), py::arg("step"), py::arg("sampling"), py::arg("background"), py::arg("threads"),
            py::arg("isovalue"));
}
