// SPDX-License-Identifier: Apache-2.0
/// @file TsFile.h
/// @brief The .ts model file: read, write, and the byte-level (de)serialisation under them.
///
/// Layout (all little-endian):
///   magic      8 bytes  "\x89TSVDB\r\n"   (detects text-mode and truncation-at-start damage)
///   version    u32      1, 2, 3 or 4 (kFormatVersion); files with a newer version are refused
///   sections   each: tag (4 ASCII bytes), payload length (u64), payload, CRC-32 (u32) of tag,
///              length and payload. Order: HEAD, MASK, one ATTR per attribute (with materials
///              one per part: an attribute's parts in material order), BERR*, META, END.
///              Unknown tags with a valid checksum are skipped (forward-compatible additions).
/// A "frame" (version 2) is: raw size (varint), and when it is not 0, the zstd frame's size
/// (varint) and the zstd frame of the raw bytes.
/// HEAD: domain origin (3 x i32), root size (i32), root counts (3 x i32), index-to-world
///       matrix (16 x f64), source active voxel count (u64), attribute count (u32).
/// MASK: log2 block size (u8), block count (u64), then the active blocks in ascending (x,y,z)
///       order as zig-zag varint deltas of their coordinates (version 2: in a frame).
///       Version 3 adds a frame of the voxel mask (empty when there is none): the partial
///       block count (varint), then per partial block, in block order, its index in the
///       block list (varint: minus the previous partial block's index, the first counted
///       from -1) and its 512 voxel bits (8 x u64, OpenVDB's leaf mask order). The other
///       blocks are wholly active.
///       Version 4 adds a frame of the material labels (empty without materials; then the
///       voxel mask frame is empty, as the labels imply it): the material count K (varint),
///       per block in block order its label (u8: 1 ... K, or 0 for a block of several labels
///       or with unlabelled voxels), then per such block, in block order, its 512 voxel labels
///       (u8, OpenVDB's leaf order, 0 where no material is).
/// ATTR, version 1: name, type (u8), precision (u8), background (channels x f64), octree split
///       bits (bit count u64 + packed bytes, pre-order per root: the structure, not a box
///       list), anchor count (u64), control values (anchors x channels, f32 or f64), fit
///       statistics.
/// ATTR, version 2: name, type (u8), precision (u8), coding (u8: 0 lossless, 1 quantised),
///       background (channels x f64); the split bits grouped by depth: depth count (u8), then
///       per depth its bit count (varint) and a frame of its packed bits (each depth's bits in
///       pre-order; shallow depths are mostly splits, deep ones mostly leaves); anchor count
///       (u64); lossless: a frame of the values (f32 or f64 as precision says) as byte planes
///       (every value's first byte, then every second byte, ...); quantised: the step (f64)
///       and the coded integers k (varint length + io/ControlCoding.h's stream), each value
///       being background[c] + k * step (then rounded to the precision); fit statistics.
/// BERR: (optional, after the ATTRs, one per attribute that has them) attribute index (u32),
///       block count (u64, = MASK's), mean fitting error per active block (f32, MASK order;
///       version 2: bfloat16, the high half of the f32 rounded to nearest, 8 significant
///       bits, as byte planes in a frame).
/// META: count (u32), then key/value string pairs. Strings are u32 length + UTF-8 bytes
///       (version 2: in a frame).
/// Version 3 is version 2 with the voxel mask, version 4 version 3 with the material labels.
/// Versions 2 to 4 are deterministic: the same bytes for any thread count.
///
/// Every size field is checked against the bytes that remain before anything is allocated,
/// so a corrupt file raises FormatError and never allocates absurd memory.
#pragma once

#include <tsvdb/model/TSplineVolume.h>

#include <cstdint>
#include <string>
#include <vector>

namespace tsvdb {
namespace io {

/// The newest version this build writes and reads (it reads every older one).
constexpr uint32_t kFormatVersion = 4;

/// Format version of serialised data (after checking the magic number).
/// @throw FormatError naming @a source if the data is not a .ts file.
uint32_t formatVersion(const uint8_t* data, size_t size, const std::string& source);

/// How a model is written.
struct WriteOptions {
    /// Format version: 4, 3 (it cannot hold materials), 2 (nor a voxel mask) or 1 (nor
    /// quantised attributes); 0, the default: the oldest of 3 and 4 that holds the model, so
    /// that a model without materials stays readable by the builds that read version 3.
    uint32_t version = 0;
    int zstdLevel = 19;
    bool threaded = true;
};

/// Serialise a model to bytes. Deterministic: the same bytes for any thread count.
/// @throw ValueError if @a options ask for a version that cannot hold the model.
std::vector<uint8_t> serializeModel(const model::TSplineVolume& model, const WriteOptions& options = WriteOptions());

/// Where the bytes of a file go (for tsinfo and benchmarks).
struct FileLayout {
    struct Section {
        std::string tag;
        uint64_t bytes = 0; ///< with the tag, length and checksum
        int attribute = -1; ///< the attribute an ATTR or BERR section belongs to; -1 for shared ones
    };
    struct Attribute {
        uint64_t structureBytes = 0; ///< octree split bits
        uint64_t valueBytes = 0;     ///< anchor count, quantisation step and control values
        std::string coding;          ///< "lossless" or "quantised"
        double quantisationStep = 0.0;
    };
    std::vector<Section> sections;
    std::vector<Attribute> attributes;
};

/// How a model is read.
struct ReadOptions {
    /// Bezier extraction of the attributes: Eager (all at load) or Lazy (per cell at the first
    /// evaluation; cheaper for consumers that evaluate part of the model, such as a renderer).
    model::Extraction extraction = model::Extraction::Eager;
    /// With Extraction::Bricks: build each attribute's bricks from its octree and anchor keys
    /// alone and keep only them (Attribute::evaluationOnly): no knots, anchors or control values
    /// are held, the least time and memory to a model that evaluates and renders. Such a
    /// model cannot be written. Ignored with other extractions.
    bool evaluationOnly = false;
    /// If set, receives where the file's bytes go.
    FileLayout* layout = nullptr;
};

/// Parse a model from bytes. @a source names the data in error messages (a file name).
/// @throw FormatError naming @a source and the problem.
model::TSplineVolume deserializeModel(const uint8_t* data, size_t size, const std::string& source,
                                      const ReadOptions& options = ReadOptions());

/// Write a model to @a path via a temporary file in the same folder, renamed into place.
/// @throw IoError if the file cannot be written.
void writeModel(const model::TSplineVolume& model, const std::string& path,
                const WriteOptions& options = WriteOptions());

/// Read a model. @throw IoError (unreadable) or FormatError (malformed), naming @a path.
model::TSplineVolume readModel(const std::string& path, const ReadOptions& options = ReadOptions());

/// Read a whole file into memory. @throw IoError naming the file.
std::vector<uint8_t> readFileBytes(const std::string& path);

/// Write bytes atomically: temporary file in the same folder (PATH.tmp.PID.N), fsync, rename.
/// A writer killed before its rename leaves its temporary file; the next write of the same path
/// removes those whose process no longer runs. @throw IoError naming the file.
void writeFileAtomic(const std::string& path, const void* data, size_t size);

/// Same, for a writer that streams into the temporary file path it is given.
template <typename WriteFn> void writeAtomicVia(const std::string& path, WriteFn&& fn);

namespace detail {
std::string tempPathFor(const std::string& path);
/// Remove PATH.tmp.PID.N files in PATH's folder whose process PID no longer runs (left by a
/// writer that was killed); never one of a running process.
void removeStaleTemps(const std::string& path);
void commitTemp(const std::string& tmp, const std::string& path);
void removeQuietly(const std::string& path);
} // namespace detail

template <typename WriteFn> void writeAtomicVia(const std::string& path, WriteFn&& fn)
{
    detail::removeStaleTemps(path);
    const std::string tmp = detail::tempPathFor(path);
    try {
        fn(tmp);
        detail::commitTemp(tmp, path);
    } catch (...) {
        detail::removeQuietly(tmp);
        throw;
    }
}

} // namespace io
} // namespace tsvdb
