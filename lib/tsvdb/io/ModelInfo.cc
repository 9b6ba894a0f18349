// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/ModelInfo.h>

#include <tsvdb/util/Json.h>

#include <algorithm>
#include <iomanip>
#include <sstream>

namespace tsvdb {
namespace io {

namespace {

std::string num(double v)
{
    std::ostringstream o;
    o << std::setprecision(10) << v;
    return o.str();
}

} // namespace

openvdb::BBoxd worldDomain(const model::TSplineVolume& m)
{
    const auto dom = m.domain();
    openvdb::BBoxd world;
    for (int c = 0; c < 8; ++c) {
        const openvdb::Vec3d p((c & 1) ? dom.hi[0] : dom.lo[0], (c & 2) ? dom.hi[1] : dom.lo[1],
                               (c & 4) ? dom.hi[2] : dom.lo[2]);
        const openvdb::Vec3d w = m.indexToWorld(p);
        if (c == 0) world = openvdb::BBoxd(w, w);
        else world.expand(w);
    }
    return world;
}

std::vector<AttributeSummary> summarize(const model::TSplineVolume& m, const ModelFileInfo* file)
{
    std::vector<AttributeSummary> attrs;
    for (size_t i = 0; i < m.attributeCount(); ++i) {
        const auto& a = m.attribute(i);
        AttributeSummary s;
        s.name = a.name();
        s.type = model::typeName(a.type());
        s.elementsKnown = a.extraction() == model::Extraction::Eager;
        s.coding = a.quantisationStep() > 0.0 ? "quantised" : "lossless";
        s.quantisationStep = s.quantisationStepMax = a.quantisationStep();
        // A model of materials: the parts' sums (the deepest part's depth, the largest step).
        for (size_t k = 0; k < m.partCount(); ++k) {
            const auto& p = m.part(i, k);
            s.controlPoints += p.lattice().anchorCount();
            s.cells += p.lattice().cellCount();
            if (s.elementsKnown) {
                s.elements += p.lattice().elementCount();
                s.rationalElements += p.field().rationalElementCount();
            }
            s.depth = std::max(s.depth, p.lattice().maxDepth());
            s.quantisationStep = std::min(s.quantisationStep, p.quantisationStep());
            s.quantisationStepMax = std::max(s.quantisationStepMax, p.quantisationStep());
        }
        s.minCell = a.lattice().rootSize() >> s.depth;
        if (file && i < file->layout.attributes.size()) {
            s.structureBytes = file->layout.attributes[i].structureBytes;
            s.valueBytes = file->layout.attributes[i].valueBytes;
        }
        attrs.push_back(s);
    }
    if (file)
        for (const auto& sec : file->layout.sections)
            if (sec.attribute >= 0 && size_t(sec.attribute) < attrs.size()) attrs[size_t(sec.attribute)].bytes += sec.bytes;
    return attrs;
}

std::string modelInfoJson(const model::TSplineVolume& m, const ModelFileInfo* file)
{
    using util::jsonEscape;
    const std::vector<AttributeSummary> attrs = summarize(m, file);
    size_t totalCp = 0;
    bool lattices = true; // an attribute read for evaluation only keeps no lattice to count
    for (size_t i = 0; i < attrs.size(); ++i) {
        totalCp += attrs[i].controlPoints;
        lattices = lattices && !m.attribute(i).isEvaluationOnly();
    }
    auto count = [](bool known, size_t n) { return known ? std::to_string(n) : std::string("null"); };
    const auto dom = m.domain();
    const openvdb::BBoxd world = worldDomain(m);
    const auto vs = m.transform()->voxelSize();
    const auto& M = m.indexToWorld();
    auto bits = [&](uint64_t b) {
        return file && m.activeVoxelCount() ? num(8.0 * double(b) / double(m.activeVoxelCount())) : std::string("null");
    };

    std::ostringstream o;
    o << "{\n  \"file\": " << (file ? "\"" + jsonEscape(file->path) + "\"" : std::string("null"))
      << ",\n  \"format_version\": " << (file ? std::to_string(file->formatVersion) : std::string("null"))
      << ",\n  \"file_bytes\": " << (file ? std::to_string(file->bytes) : std::string("null"))
      << ",\n  \"domain_index\": {\"min\": [" << dom.lo[0] << ", " << dom.lo[1] << ", " << dom.lo[2]
      << "], \"max\": [" << dom.hi[0] << ", " << dom.hi[1] << ", " << dom.hi[2] << "]},\n  \"domain_world\": {\"min\": ["
      << num(world.min()[0]) << ", " << num(world.min()[1]) << ", " << num(world.min()[2]) << "], \"max\": ["
      << num(world.max()[0]) << ", " << num(world.max()[1]) << ", " << num(world.max()[2]) << "]},\n  \"root_size\": "
      << m.rootSize() << ",\n  \"index_to_world\": [";
    for (int i = 0; i < 4; ++i) {
        o << (i ? ", " : "") << "[";
        for (int j = 0; j < 4; ++j) o << (j ? ", " : "") << num(M(i, j));
        o << "]";
    }
    o << "],\n  \"voxel_size\": [" << num(vs[0]) << ", " << num(vs[1]) << ", " << num(vs[2])
      << "],\n  \"active_blocks\": " << m.activeBlocks().count() << ",\n  \"block_size\": "
      << m.activeBlocks().blockSize() << ",\n  \"partial_blocks\": " << m.activeBlocks().partialBlockCount()
      << ",\n  \"materials\": " << m.activeBlocks().materialCount()
      << ",\n  \"mixed_blocks\": " << m.activeBlocks().mixedBlockCount()
      << ",\n  \"active_voxels\": " << m.activeVoxelCount()
      << ",\n  \"bits_per_active_voxel\": " << bits(file ? file->bytes : 0) << ",\n  \"control_points\": " << count(lattices, totalCp)
      << ",\n  \"attributes\": [";
    for (size_t i = 0; i < attrs.size(); ++i) {
        const auto& s = attrs[i];
        const model::FitStats st = m.fitStats(i);
        const bool lat = !m.attribute(i).isEvaluationOnly();
        o << (i ? "," : "") << "\n    {\"name\": \"" << jsonEscape(s.name) << "\", \"type\": \"" << s.type
          << "\", \"evaluation_only\": " << (lat ? "false" : "true")
          << ", \"control_points\": " << count(lat, s.controlPoints) << ", \"cells\": " << count(lat, s.cells)
          << ", \"elements\": " << count(lat && s.elementsKnown, s.elements)
          << ", \"rational_elements\": " << count(lat && s.elementsKnown, s.rationalElements)
          << ", \"depth\": " << count(lat, size_t(s.depth)) << ", \"min_cell\": " << count(lat, size_t(s.minCell))
          << ", \"coding\": \"" << s.coding
          << "\", \"quantisation_step\": " << num(s.quantisationStep) << ", \"quantisation_step_pct\": "
          << num(st.valid && st.valueMax > st.valueMin ? 100 * s.quantisationStep / (st.valueMax - st.valueMin) : 0.0)
          << ", \"quantisation_step_max\": " << num(s.quantisationStepMax)
          << ", \"bytes\": " << (file ? std::to_string(s.bytes) : std::string("null"))
          << ", \"structure_bytes\": " << (file ? std::to_string(s.structureBytes) : std::string("null"))
          << ", \"value_bytes\": " << (file ? std::to_string(s.valueBytes) : std::string("null"))
          << ", \"bits_per_active_voxel\": " << bits(s.bytes) << ", \"bits_per_control_point\": "
          << (file && lat ? num(s.controlPoints ? 8.0 * double(s.valueBytes) / double(s.controlPoints) : 0.0)
                          : std::string("null"))
          << ", \"background\": [";
        for (size_t c = 0; c < m.attribute(i).background().size(); ++c)
            o << (c ? ", " : "") << num(m.attribute(i).background()[c]);
        o << "]";
        if (st.valid) {
            o << ", \"fit\": {\"samples\": " << st.sampleCount << ", \"value_min\": " << num(st.valueMin)
              << ", \"value_max\": " << num(st.valueMax) << ", \"max_error_pct\": " << num(100 * st.maxError)
              << ", \"mean_error_pct\": " << num(100 * st.meanError) << ", \"rmse\": " << num(st.rmse)
              << ", \"tolerance_pct\": " << num(100 * st.tolerance) << ", \"tolerance_reached\": "
              << (st.toleranceReached ? "true" : "false") << ", \"smoothing\": " << num(st.smoothing)
              << ", \"seconds\": " << num(st.seconds) << ", \"iterations\": [";
            for (size_t k = 0; k < st.iterations.size(); ++k) {
                const auto& it = st.iterations[k];
                o << (k ? ", " : "") << "{\"control_points\": " << it.controlPoints << ", \"max_error_pct\": "
                  << num(100 * it.maxError) << ", \"mean_error_pct\": " << num(100 * it.meanError)
                  << ", \"seconds\": " << num(it.seconds) << "}";
            }
            o << "]}";
        }
        o << "}";
    }
    o << "\n  ],\n  \"sections\": ";
    if (file) {
        o << "[";
        for (size_t i = 0; i < file->layout.sections.size(); ++i)
            o << (i ? ", " : "") << "{\"tag\": \"" << jsonEscape(file->layout.sections[i].tag)
              << "\", \"bytes\": " << file->layout.sections[i].bytes << "}";
        o << "]";
    } else {
        o << "null";
    }
    o << ",\n  \"metadata\": {";
    for (size_t i = 0; i < m.metadata().size(); ++i)
        o << (i ? ", " : "") << "\"" << jsonEscape(m.metadata()[i].first) << "\": \""
          << jsonEscape(m.metadata()[i].second) << "\"";
    o << "}\n}\n";
    return o.str();
}

} // namespace io
} // namespace tsvdb
