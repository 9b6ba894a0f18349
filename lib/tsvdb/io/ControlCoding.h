// SPDX-License-Identifier: Apache-2.0
/// @file ControlCoding.h
/// @brief Compact coding of an attribute's control values: uniform quantisation under a
/// guaranteed error bound, closed-loop prediction from values the decoder already has, and
/// entropy coding of the residual symbols (zstd, one stream per context).
///
/// Quantisation: control value v of channel c is stored as the integer k with
/// v' = background[c] + k * step, |v - v'| <= step / 2. The T-spline basis is non-negative and
/// a partition of unity (polynomial or rational), so the field moves by at most step / 2
/// anywhere: the bound holds for every sample, not only on average. Background anchors keep
/// k = 0 exactly.
///
/// Prediction works on the integers k (exact in any build, so the decoder repeats the
/// encoder's predictions bit for bit), coarse to fine over the octree: the level of an anchor
/// is the largest power of two h (up to the root size R) dividing all of its coordinates
/// relative to the domain origin. An anchor of level h < R sits at the midpoint of an edge, a
/// face or the centre of a cell of edge 2h, whose corners (2, 4 or 8 anchors of coarser
/// levels, always present in an octree T-lattice) predict it by their rounded mean, as SZ3's
/// interpolation predictor does on grids. Root corners are predicted by the previous root
/// corner along x, y or z; phantom anchors (the boundary layers) by the real anchor at their
/// position. The coder finds the corners without searching: it walks each level's anchors x
/// plane by x plane in index order and keeps the coarser anchors of the two x planes around
/// them in dense y-z arrays of the corners' spacing, so each corner is one array lookup and
/// memory is read front to back (two such planes: memory in proportion to the domain's y-z
/// cross-section at the finest level, not to its volume). A level's anchors depend only on
/// coarser ones, so a large level is decoded in chunks of x planes in parallel: the chunks'
/// contexts, known before any of their symbols is read, place each chunk in every stream. The
/// values are the same for any thread count.
///
/// Entropy coding: residual r = k - prediction, zig-zag mapped; each symbol goes to the stream
/// of its context (how much the corners disagree, in 16 classes by bit length of their spread;
/// per channel), as a byte (255 escapes to a varint in a separate stream). Each stream is one
/// zstd frame, so each context gets its own Huffman table and zstd's matches take the runs of
/// zeros in empty space. The encoder tries prediction with and without contexts and no
/// prediction, and keeps the smallest.
#pragma once

#include <tsvdb/lattice/TLattice.h>

#include <cstdint>
#include <string>
#include <vector>

namespace tsvdb {
namespace io {

enum class Predictor : uint8_t {
    None = 0,    ///< predict 0 (the background)
    Parents = 1, ///< the corners of the coarser cell whose split made the anchor
};

struct CodingOptions {
    /// Try the configurations below and keep the smallest (else use them as given).
    bool search = true;
    Predictor predictor = Predictor::Parents;
    /// 16 context streams per channel by the corners' disagreement, or one stream.
    bool contexts = true;
    int zstdLevel = 19;
    bool threaded = true;
};

/// What the coder produced, for reports (tsinfo, benchmarks).
struct CodingReport {
    size_t bytes = 0;
    double entropyBits = 0; ///< sum over contexts of the order-0 entropy of their symbols
    size_t escapes = 0;
    Predictor predictor = Predictor::None;
    bool contexts = false;
};

/// Encode quantised control values of lattice @a lat (built).
std::vector<uint8_t> encodeQuantised(const lattice::TLattice& lat, int channels, const std::vector<int64_t>& k,
                                     const CodingOptions& options = CodingOptions(), CodingReport* report = nullptr);

/// Decode what encodeQuantised wrote (with @a threaded, the zstd frames and the large levels in
/// parallel).
/// @throw FormatError naming @a where on malformed data.
std::vector<int64_t> decodeQuantised(const lattice::TLattice& lat, int channels, const uint8_t* data, size_t size,
                                     const std::string& where, bool threaded = true);
/// The same from what the decoder reads of the lattice: its anchor keys (ascending), domain
/// and root size (the octree may be gone).
std::vector<int64_t> decodeQuantised(const std::vector<uint64_t>& keys, const lattice::IntBox& domain, int32_t rootSize,
                                     int channels, const uint8_t* data, size_t size, const std::string& where,
                                     bool threaded = true);

} // namespace io
} // namespace tsvdb
