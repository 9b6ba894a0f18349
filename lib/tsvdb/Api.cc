// SPDX-License-Identifier: Apache-2.0
/// @file Api.cc
/// @brief The one-call API of tsvdb.h: fitGrids, read/write, bake, renderImage.
#include <tsvdb/tsvdb.h>

#include <tsvdb/util/Parallel.h>

#include <tbb/task_group.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <exception>
#include <memory>
#include <optional>

namespace tsvdb {

using openvdb::Vec3d;

namespace {

/// FitOptions::VoxelMask::Auto keeps the voxel mask when a grid's mask edge is a step in at
/// least this share of the partial blocks (fit::maskEdgeStepShare).
constexpr double kVoxelMaskStepShare = 0.9;

std::string nameOf(const openvdb::GridBase& g, size_t i)
{
    return g.getName().empty() ? "grid" + std::to_string(i) : g.getName();
}

} // namespace

TSplineVolume fitGrids(const openvdb::GridCPtrVec& grids, const FitOptions& options)
{
    const auto t0 = std::chrono::steady_clock::now();
    if (grids.empty()) throw ValueError("no grid to fit");
    for (size_t i = 0; i < grids.size(); ++i) {
        if (!grids[i]) throw ValueError("grid " + std::to_string(i) + " is null");
        const openvdb::GridBase& g = *grids[i];
        const std::string name = nameOf(g, i);
        if (!fit::fittableChannels(g))
            throw ValueError("grid '" + name + "' has unsupported value type " + g.valueType() +
                             " (supported: float, double, vec3s)");
        if (!g.transform().isLinear())
            throw ValueError("grid '" + name + "' has a non-linear (" + g.transform().mapType() +
                             ") transform; only linear transforms are supported");
        if (g.transform() != grids.front()->transform())
            throw ValueError("grids '" + nameOf(*grids.front(), 0) + "' and '" + name +
                             "' have different transforms; fit them into separate models");
        if (g.activeVoxelCount() == 0) throw ValueError("grid '" + name + "' is empty");
        for (size_t j = 0; j < i; ++j)
            if (nameOf(*grids[j], j) == name) throw ValueError("two grids are named '" + name + "'");
    }

    openvdb::MaskGrid topology(false);
    for (const auto& g : grids) {
        if (auto f = openvdb::GridBase::constGrid<openvdb::FloatGrid>(g)) topology.tree().topologyUnion(f->tree());
        else if (auto d = openvdb::GridBase::constGrid<openvdb::DoubleGrid>(g)) topology.tree().topologyUnion(d->tree());
        else if (auto v = openvdb::GridBase::constGrid<openvdb::Vec3SGrid>(g)) topology.tree().topologyUnion(v->tree());
    }
    model::ActiveBlocks blocks;
    if (options.voxelMask != FitOptions::VoxelMask::Off) blocks.setFromVoxels(topology.tree());
    else blocks.setFromTopology(topology.tree());
    if (blocks.hasVoxelMask() && options.voxelMask == FitOptions::VoxelMask::Auto) {
        double share = 0.0;
        for (const auto& g : grids) share = std::max(share, fit::maskEdgeStepShare(*g, *blocks.voxelMask()));
        if (options.log)
            options.log("", "voxel mask: " + std::to_string(blocks.partialBlockCount()) + " partial blocks, " +
                                std::to_string(int(std::lround(100 * share))) + "% of them with a step at the edge: " +
                                (share >= kVoxelMaskStepShare ? "kept" : "not kept"));
        if (share < kVoxelMaskStepShare) blocks.setVoxelMask(nullptr);
    }
    // The sources read the voxel mask through this pointer: the tree stays where it is when
    // the blocks move into the model below.
    const openvdb::MaskTree* const voxelMask = blocks.voxelMask();

    // A grid's source, with the view that skips non-finite voxels when asked for.
    auto wrap = [&options](std::unique_ptr<fit::SampleSource> src) {
        if (!options.skipNonFinite) return src;
        // The view refers to the source it filters: keep both.
        std::unique_ptr<fit::SampleSource> view = fit::skipNonFinite(*src);
        struct Owning : fit::SampleSource {
            std::unique_ptr<fit::SampleSource> base, view;
            int channels() const override { return view->channels(); }
            std::unique_ptr<Cursor> cursor() const override { return view->cursor(); }
            openvdb::CoordBBox bbox() const override { return view->bbox(); }
            std::vector<openvdb::CoordBBox> regions() const override { return view->regions(); }
            bool hasVoxelMask() const override { return view->hasVoxelMask(); }
        };
        auto o = std::make_unique<Owning>();
        o->base = std::move(src);
        o->view = std::move(view);
        return std::unique_ptr<fit::SampleSource>(std::move(o));
    };
    std::vector<std::unique_ptr<fit::SampleSource>> sources;
    openvdb::CoordBBox bbox;
    for (const auto& g : grids) {
        sources.push_back(wrap(fit::makeGridSource(g, voxelMask)));
        bbox.expand(sources.back()->bbox());
    }
    lattice::Coord origin, counts;
    model::domainFor(bbox, options.initialCell, origin, counts);
    TSplineVolume m(origin, options.initialCell, counts);
    m.setTransform(grids.front()->transform());
    m.activeBlocks() = std::move(blocks);
    m.setActiveVoxelCount(topology.activeVoxelCount());

    // Materials: per material and grid, the grid restricted to the material's voxels and a
    // source reading it through the material's mask; each part's tolerance is a fraction of
    // its whole grid's range.
    std::vector<double> ranges(grids.size(), 0.0);
    std::vector<fit::SampleStats> wholeStats(grids.size());
    std::vector<openvdb::MaskTree::Ptr> materialMasks;
    std::vector<std::vector<openvdb::GridBase::Ptr>> materialGrids; // [grid][material]
    std::vector<std::vector<std::unique_ptr<fit::SampleSource>>> materialSources;
    if (options.materials != FitOptions::Materials::Off) {
        const auto tm = std::chrono::steady_clock::now();
        for (size_t i = 0; i < grids.size(); ++i) {
            wholeStats[i] = fit::sampleStats(*sources[i], fit::gridBackground(*grids[i]));
            ranges[i] = wholeStats[i].range();
        }
        fit::MaterialOptions mo = options.materialOptions;
        mo.threaded = options.threaded;
        if (options.materials == FitOptions::Materials::On) mo.minCoverage = mo.minInterfaceShare = 0.0;
        fit::MaterialSplit split = fit::segmentMaterials(grids, ranges, topology.tree(), mo);
        if (options.log) {
            char line[320];
            std::snprintf(line, sizeof(line),
                          "materials: %zu regions, %zu of at least %llu voxels holding %.1f%% of the voxels, "
                          "%.1f%% of the %llu faces between regions between two of those: %d materials (%.2f s)",
                          split.regions, split.largeRegions, (unsigned long long)mo.minVoxels, 100.0 * split.coverage,
                          split.regionFaces ? 100.0 * double(split.interfaceFaces) / double(split.regionFaces) : 0.0,
                          (unsigned long long)split.regionFaces, split.count >= 2 ? split.count : 0,
                          std::chrono::duration<double>(std::chrono::steady_clock::now() - tm).count());
            options.log("", line);
        }
        if (split.count >= 2) {
            sources.clear(); // they read the voxel mask that the labels replace
            m.activeBlocks().setLabels(*split.labels, split.count);
            materialGrids.resize(grids.size());
            materialSources.resize(grids.size());
            for (int k = 1; k <= split.count; ++k) materialMasks.push_back(fit::materialMask(*split.labels, k));
            for (size_t i = 0; i < grids.size(); ++i)
                for (int k = 0; k < split.count; ++k) {
                    materialGrids[i].push_back(fit::restrictToMask(*grids[i], *materialMasks[size_t(k)]));
                    materialSources[i].push_back(wrap(fit::makeGridSource(materialGrids[i].back(),
                                                                          materialMasks[size_t(k)].get())));
                }
        }
    }
    const size_t parts = m.partCount();

    // At once or one at a time: each fit is deterministic for any thread count, so the model
    // is the same; only the wall time and the peak memory differ.
    uint64_t sampleVoxels = 0;
    for (const auto& src : sources)
        for (const auto& box : src->regions()) sampleVoxels += uint64_t(box.volume());
    for (const auto& perGrid : materialSources)
        for (const auto& src : perGrid)
            for (const auto& box : src->regions()) sampleVoxels += uint64_t(box.volume());
    const bool together =
        grids.size() > 1 && (options.concurrency == FitOptions::Concurrency::Together ||
                             (options.concurrency == FitOptions::Concurrency::Auto &&
                              (options.solveBlockSize == 0 || sampleVoxels <= 2 * uint64_t(options.solveBlockSize))));
    if (options.log && grids.size() > 1)
        options.log("", std::to_string(grids.size()) + " grids, up to " + std::to_string(sampleVoxels) +
                            " samples in all: fitted " + (together ? "at the same time" : "one at a time"));
    std::vector<std::vector<model::Attribute>> fitted(grids.size());
    // Fits at the same time: one that fails stops the others through their cancel callback.
    // No exception leaves a task: a task group that sees one cancels its context, and with
    // it the parallel loops inside the fits still running, which would then go on with
    // half-computed data.
    std::vector<std::exception_ptr> errors(grids.size());
    std::atomic<bool> failed{false};
    auto fitOne = [&](size_t i) {
        const openvdb::GridBase& g = *grids[i];
        const std::string name = nameOf(g, i);
        for (size_t k = 0; k < parts; ++k) {
            // The part's label in the callbacks: the grid's name, and its material if any.
            const std::string label =
                parts > 1 ? name + " (material " + std::to_string(k + 1) + "/" + std::to_string(parts) + ")" : name;
            fit::FitOptions fo = options; // the attribute's options (the grid-level callbacks below)
            fo.progress = nullptr;
            fo.log = nullptr;
            if (together)
                fo.cancel = [&failed, &options] { return failed.load() || (options.cancel && options.cancel()); };
            if (options.progress)
                fo.progress = [&options, label](int it, const model::IterationStats& s) { options.progress(label, it, s); };
            if (options.log) fo.log = [&options, label](const std::string& line) { options.log(label, line); };
            if (parts > 1) fo.valueRange = ranges[i];
            const fit::SampleSource& src = parts > 1 ? *materialSources[i][k] : *sources[i];
            fitted[i].push_back(fit::fitAttribute(name, src, fit::gridBackground(g), m, fo));
            if (parts > 1) {
                // The part's statistics over its own samples, against the whole grid's range.
                model::FitStats st = fitted[i].back().fitStats();
                st.valueMin = *std::min_element(wholeStats[i].vmin, wholeStats[i].vmin + src.channels());
                st.valueMax = *std::max_element(wholeStats[i].vmax, wholeStats[i].vmax + src.channels());
                fitted[i].back().setFitStats(st);
                materialSources[i][k].reset(); // its grid and mask go with the model's fit
                materialGrids[i][k].reset();
            }
        }
    };
    if (together) {
        tbb::task_group tg;
        for (size_t i = 0; i < grids.size(); ++i)
            tg.run([&fitOne, &errors, &failed, i] {
                try {
                    fitOne(i);
                } catch (...) {
                    errors[i] = std::current_exception();
                    failed = true;
                }
            });
        tg.wait();
        // The first grid's own error, not the cancellation it caused in the others (all of
        // them Cancelled: the caller's cancel).
        std::exception_ptr first;
        for (const std::exception_ptr& e : errors) {
            if (!e) continue;
            if (!first) first = e;
            try {
                std::rethrow_exception(e);
            } catch (const Cancelled&) {
                continue;
            } catch (...) {
                std::rethrow_exception(e);
            }
        }
        if (first) std::rethrow_exception(first);
    } else {
        for (size_t i = 0; i < grids.size(); ++i) fitOne(i);
    }
    for (size_t i = 0; i < grids.size(); ++i) {
        const openvdb::GridBase& g = *grids[i];
        const std::string name = nameOf(g, i);
        if (parts > 1) {
            // The renderer's adaptive sampling reads one mean error per block: the largest
            // of the parts' (each is 0 where its material has no sample).
            std::vector<float> be = fitted[i].front().blockErrors();
            for (size_t k = 1; k < parts; ++k) {
                const std::vector<float>& e = fitted[i][k].blockErrors();
                if (e.size() != be.size()) continue;
                for (size_t b = 0; b < be.size(); ++b) be[b] = std::max(be[b], e[b]);
            }
            for (size_t k = 1; k < parts; ++k) fitted[i][k].setBlockErrors({});
            fitted[i].front().setBlockErrors(std::move(be));
        }
        m.addAttribute(std::move(fitted[i]));
        // What bake() and ts2vdb need to give the grid back as it came: value type and class.
        m.setMeta("grid." + name + ".value_type", g.valueType());
        m.setMeta("grid." + name + ".class", openvdb::GridBase::gridClassToString(g.getGridClass()));
        // The renderer's default camera looks at the centre of this box, as vdb_render does.
        const openvdb::CoordBBox abb = g.evalActiveVoxelBoundingBox();
        m.setMeta("grid." + name + ".active_bbox",
                  std::to_string(abb.min()[0]) + " " + std::to_string(abb.min()[1]) + " " + std::to_string(abb.min()[2]) +
                      " " + std::to_string(abb.max()[0]) + " " + std::to_string(abb.max()[1]) + " " +
                      std::to_string(abb.max()[2]));
    }
    m.setMeta("tsvdb_version", TSVDB_VERSION_STRING);
    m.setMeta("fit_seconds", std::to_string(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count()));
    return m;
}

TSplineVolume fitGrids(const openvdb::GridPtrVec& grids, const FitOptions& options)
{
    return fitGrids(openvdb::GridCPtrVec(grids.begin(), grids.end()), options);
}

TSplineVolume fitGrid(const openvdb::GridBase& grid, const FitOptions& options)
{
    // A non-owning pointer: the grid outlives the call, and nothing keeps it afterwards.
    return fitGrids(openvdb::GridCPtrVec{openvdb::GridBase::ConstPtr(&grid, [](const openvdb::GridBase*) {})}, options);
}

TSplineVolume read(const std::string& path, const io::ReadOptions& options) { return io::readModel(path, options); }

void write(const TSplineVolume& model, const std::string& path, const io::WriteOptions& options)
{
    io::writeModel(model, path, options);
}

namespace {

template <typename GridT>
typename GridT::Ptr bakeTargets(const TSplineVolume& m, const std::string& attribute, const io::BakeTargets& t,
                                const openvdb::math::Transform& xform, double backgroundTolerance)
{
    using ValueT = typename GridT::ValueType;
    constexpr bool kVector = openvdb::VecTraits<ValueT>::IsVec;
    const size_t ai = m.attributeIndex(attribute);
    const model::Attribute& a = m.attribute(ai);
    const int ch = a.channels();
    if (ch != (kVector ? 3 : 1))
        throw ValueError("attribute '" + a.name() + "' has " + std::to_string(ch) + " channel(s); bake it into a " +
                         (ch == 3 ? "Vec3SGrid or Vec3DGrid" : "FloatGrid or DoubleGrid"));
    auto toValue = [](const double* v) {
        if constexpr (kVector) {
            using S = typename openvdb::VecTraits<ValueT>::ElementType;
            return ValueT(S(v[0]), S(v[1]), S(v[2]));
        } else {
            return ValueT(v[0]);
        }
    };
    const size_t n = t.voxels.size();
    std::vector<double> values(n * size_t(ch));
    m.valuesIndex(ai, t.modelIndex.data(), n, values.data(), /*masked=*/true, /*threaded=*/true);
    const model::FitStats& fs = a.fitStats();
    const double range = fs.valid && fs.valueMax > fs.valueMin ? fs.valueMax - fs.valueMin : 1.0;
    const double tol = backgroundTolerance > 0.0 ? backgroundTolerance * range : -1.0;

    typename GridT::Ptr g = GridT::create(toValue(a.background().data()));
    auto acc = g->getAccessor();
    for (size_t i = 0; i < n; ++i) {
        const double* v = values.data() + i * size_t(ch);
        if (tol >= 0.0) {
            bool near = true;
            for (int c = 0; c < ch; ++c) near = near && std::abs(v[c] - a.background()[size_t(c)]) <= tol;
            if (near) continue;
        }
        acc.setValue(t.voxels[i], toValue(v));
    }
    g->setName(a.name());
    g->setTransform(xform.copy());
    const std::string cls = m.meta("grid." + a.name() + ".class");
    if (!cls.empty()) g->setGridClass(openvdb::GridBase::stringToGridClass(cls));
    return g;
}

} // namespace

template <typename GridT>
typename GridT::Ptr bake(const TSplineVolume& model, const std::string& attribute, const openvdb::GridBase& like)
{
    return bakeTargets<GridT>(model, attribute, io::likeTargets(model, like), like.transform(), 0.0);
}

template <typename GridT>
typename GridT::Ptr bake(const TSplineVolume& model, const std::string& attribute, const openvdb::math::Transform& xform,
                         const openvdb::CoordBBox& bbox, double backgroundTolerance)
{
    if (!(backgroundTolerance >= 0.0)) throw ValueError("bake: the background tolerance must be >= 0");
    return bakeTargets<GridT>(model, attribute, io::transformTargets(model, xform, bbox), xform, backgroundTolerance);
}

#define TSVDB_BAKE(G)                                                                                              \
    template G::Ptr bake<G>(const TSplineVolume&, const std::string&, const openvdb::GridBase&);                   \
    template G::Ptr bake<G>(const TSplineVolume&, const std::string&, const openvdb::math::Transform&,              \
                            const openvdb::CoordBBox&, double);
TSVDB_BAKE(openvdb::FloatGrid)
TSVDB_BAKE(openvdb::DoubleGrid)
TSVDB_BAKE(openvdb::Vec3SGrid)
TSVDB_BAKE(openvdb::Vec3DGrid)
#undef TSVDB_BAKE

namespace {

render::CameraSettings cameraWithTarget(const TSplineVolume& model, const RenderOptions& o, const openvdb::Vec3d& target)
{
    render::CameraSettings cs = o.camera;
    if (!cs.lookat && o.aimAtCentre) {
        cs.lookat = true;
        cs.target = target;
    }
    if (o.frame) {
        // The bounding sphere of the active voxels (world units), seen whole within the smaller
        // field of view: the camera backs off from the target along its view direction.
        // The region that can render: the active blocks (the source's active voxels may stop
        // short of them, and the model may be faintly non-zero in the rest of a block).
        const openvdb::BBoxd box = render::activeBlocksIndexBox(model);
        double radius = 0.0;
        for (int c = 0; c < 8; ++c) {
            const openvdb::Vec3d p((c & 1) ? box.max()[0] + 0.5 : box.min()[0] - 0.5,
                                   (c & 2) ? box.max()[1] + 0.5 : box.min()[1] - 0.5,
                                   (c & 4) ? box.max()[2] + 0.5 : box.min()[2] - 0.5);
            radius = std::max(radius, (model.indexToWorld(p) - target).length());
        }
        radius *= 1.05; // a margin: the sphere's outline would touch the frame
        const render::Camera probe(cs);
        openvdb::Vec3d dir = probe.centreRay().dir;
        if (cs.lookat) {
            dir = cs.target - cs.translate;
            if (dir.length() < 1e-12) dir = openvdb::Vec3d(0, 0, -1);
            dir.normalize();
        }
        const double aspect = double(cs.height) / double(cs.width);
        if (cs.perspective) {
            const double halfH = std::atan(0.5 * cs.aperture / cs.focal); // horizontal half-angle
            const double halfV = std::atan(std::tan(halfH) * aspect);
            const double half = std::min(halfH, halfV);
            cs.translate = target - dir * (radius / std::sin(half));
        } else {
            cs.frame = 2.0 * radius / std::min(1.0, aspect);
            cs.translate = target - dir * (2.0 * radius + 1.0);
        }
        cs.lookat = true;
        cs.target = target;
    }
    return cs;
}

} // namespace

render::CameraSettings cameraFor(const TSplineVolume& model, const RenderOptions& options)
{
    const render::AttributeChoice ch = render::pickAttributes(model, options.settings);
    const std::string scalar = model.attribute(size_t(ch.scalar)).name();
    return cameraWithTarget(model, options, model.indexToWorld(render::activeIndexBox(model, scalar).getCenter()));
}

render::Image renderImage(const TSplineVolume& model, const RenderOptions& options)
{
    if (const std::string e = options.camera.validate(); !e.empty()) throw ValueError(e);
    if (const std::string e = options.settings.validate(); !e.empty()) throw ValueError(e);
    const render::Renderer renderer(model, options.settings, options.threaded);
    const render::Camera camera(cameraWithTarget(model, options, renderer.defaultTarget()));
    return renderer.render(camera, options.stats, options.threaded);
}

} // namespace tsvdb
