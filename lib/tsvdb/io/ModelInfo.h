// SPDX-License-Identifier: Apache-2.0
/// @file ModelInfo.h
/// @brief What a model holds, as tsinfo prints it: per-attribute summaries and the JSON
/// description of `tsinfo --json` (also the Python module's Model.info()).
#pragma once

#include <tsvdb/io/TsFile.h>
#include <tsvdb/model/TSplineVolume.h>

#include <cstdint>
#include <string>
#include <vector>

namespace tsvdb {
namespace io {

/// The file a model was read from, when there is one.
struct ModelFileInfo {
    std::string path;
    uint32_t formatVersion = 0;
    uint64_t bytes = 0;
    FileLayout layout; ///< from ReadOptions::layout
};

struct AttributeSummary {
    std::string name, type;
    size_t controlPoints = 0, cells = 0, elements = 0, rationalElements = 0;
    /// Whether elements and rationalElements are known: an attribute read with lazy
    /// extraction has cut and extracted none of its cells yet.
    bool elementsKnown = false;
    int depth = 0, minCell = 0;
    std::string coding;            ///< "lossless" or "quantised"
    double quantisationStep = 0.0; ///< value units; 0 when lossless (with materials, the least part's)
    double quantisationStepMax = 0.0; ///< the largest part's step (quantisationStep without materials)
    /// From the file (0 without one): its ATTR and BERR sections, and of ATTR the octree
    /// structure and the values.
    uint64_t bytes = 0, structureBytes = 0, valueBytes = 0;
};

/// The world-space bounding box of the model's domain (its eight corners transformed).
openvdb::BBoxd worldDomain(const model::TSplineVolume& m);

/// One summary per attribute of @a m; byte counts from @a file when given.
std::vector<AttributeSummary> summarize(const model::TSplineVolume& m, const ModelFileInfo* file = nullptr);

/// The JSON object `tsinfo --json` prints (domain, transform, active blocks, attributes with
/// their fit statistics, sections, metadata). Without @a file the file's fields (path,
/// version, sizes, sections) are null.
std::string modelInfoJson(const model::TSplineVolume& m, const ModelFileInfo* file = nullptr);

} // namespace io
} // namespace tsvdb
