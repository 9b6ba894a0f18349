// SPDX-License-Identifier: Apache-2.0
/// @file Fitter.h
/// @brief Least-squares fitting of T-spline attributes to voxel data with thin-plate smoothing
/// and adaptive local refinement (METHOD.md sections 5-6).
///
/// Energy, in voxel (index) units:
///   E(p) = sum_k |M(x_k) - Q_k|^2 + sigma * integral over the domain of
///          (M_uu^2 + M_vv^2 + M_ww^2 + 2 M_uv^2 + 2 M_uw^2 + 2 M_vw^2) dV
/// The data term sums over samples (one per voxel) and the smoothing term integrates over
/// voxel volume, so sigma is a ratio "per voxel" that does not depend on the voxel count or
/// on the cell sizes of the lattice. The integral is exact per Bezier element (separable
/// 4-point Gauss sums of products of cubic pieces). Near T-junctions, where the basis is
/// normalised, it is taken of the numerator sum_a p_a B_a, whose curvature differs from M's
/// only through the slowly varying normaliser; this keeps the term separable and exact and
/// still gives every control point (also those without samples) a well-posed value.
///
/// Normal equations (A^T A + sigma S) p = A^T Q are assembled into a precomputed sparse pattern
/// of their lower triangle (the only part stored). Blending functions are products of 1-D
/// B-splines, so the thin-plate term, and the data term wherever every position is a sample
/// and the basis needs no normalisation, factor into 1-D sums and integrals of pairs of axis
/// functions (fit/SeparableTerms.h): each entry is computed from a few table look-ups, row by
/// row. Elements then add their right-hand sides, and, where a position lacks a sample or the
/// basis is normalised, their exact data Gram minus the separable one, in parallel over
/// spatial blocks of 125 colours that cannot share an anchor, so sums happen in a fixed order:
/// results are bit-identical for any thread count. They are solved by conjugate gradients
/// preconditioned with an incomplete Cholesky factor of the pruned matrix; the channels of a
/// vector attribute share each matrix pass.
///
/// fitAttribute first refines the lattice from the data (refineByLocalFit), widens the bands
/// of finest cells by one cell (widenFinestBands), solves once globally (in spatial blocks
/// beyond FitOptions::solveBlockSize unknowns), then splits the cells above the tolerance and
/// re-solves locally around them (FitOptions::localRings), measuring the error of the whole
/// model after every solve (streamed: the measured models keep no Bezier elements).
#pragma once

#include <tsvdb/fit/SampleSource.h>
#include <tsvdb/model/TSplineVolume.h>

#include <functional>
#include <optional>
#include <string>
#include <vector>

namespace tsvdb {
namespace fit {

struct FitOptions {
    double tolerance = 0.01;    ///< target max error as a fraction of the value range
    /// > 0: the value range that tolerance and the errors are fractions of, instead of the
    /// samples' own (with the background); a material's fit takes its whole grid's.
    double valueRange = 0.0;
    double smoothing = 1e-5;    ///< sigma (see file comment)
    int maxIterations = 8;      ///< fit + refine rounds
    int initialCell = 8;        ///< initial cell edge in voxels (power of two)
    int minCell = 1;            ///< cells are not split below this edge (voxels)
    /// Cells are split when their max error exceeds markThreshold * tolerance. Below 1, the
    /// cells just under the tolerance next to those above it split in the same round: along a
    /// sharp interface the error is nearly the same everywhere, and splitting only the cells
    /// above the tolerance moves the maximum to their neighbours, round after round.
    double markThreshold = 0.8;
    /// Mark cells whose max error exceeds max(markThreshold * tolerance, markFraction * max error):
    /// 0 splits every cell above the tolerance; larger values concentrate refinement where the
    /// error is largest (at interfaces) and leave cells that only ring near them.
    double markFraction = 0.0;
    /// Before the first global solve, refine where the data is not locally smooth at the cell's
    /// scale (see refineByLocalFit): the lattice starts near its final shape, so the global
    /// solves are few and refinement does not follow the ringing of coarse fits.
    bool localRefinement = true;
    /// With localRefinement: then split every cell of edge 2 minCell that touches a cell of
    /// edge minCell, before the first solve. After a solve on the locally refined lattice the
    /// cells above the tolerance are almost all on either side of those transitions (the
    /// coarser cells' functions reach into the band of finest cells), so the refinement rounds
    /// would split these cells anyway, one expensive re-solve later. Split up front, the first
    /// solve usually meets the tolerance with room to spare, and the larger quantisation step
    /// that room allows saves more bits than the extra control points cost.
    bool widenFinestBands = true;
    /// After a refinement, re-solve only for the new and changed anchors and this many rings
    /// of neighbours around them (anchors sharing an element; each ring is about three knot
    /// intervals), holding the others; 0 re-solves globally. The error is always measured on
    /// the whole model afterwards. A local solve over more than 80% of the anchors runs globally.
    /// One ring by default: a second one gives the same iterations and errors at more time and
    /// memory, mostly by making the free set large enough for a global solve.
    int localRings = 1;
    /// Anchors whose support holds no sample keep their start value (the background, or after
    /// a refinement the model at their Greville points) instead of being solved for: the data
    /// term does not depend on them, and the thin-plate term alone, which would move them,
    /// leaves CG its slowest modes. The model there is the background, as in the source.
    bool holdUnsampledAnchors = true;
    /// Keep the octree 2:1 graded after each refinement (no cell next to one more than twice
    /// its size), which avoids large errors where fine cells meet coarse ones.
    bool graded = true;
    /// CG stops when the preconditioned residual's largest entry (the estimated largest
    /// control-value correction still to come) is at most solverTolerance * tolerance * the
    /// value range: by default the error allowed. The estimate is very pessimistic, so tighter
    /// values change the max and mean errors little and cost iterations; they do leave less
    /// noise in the control values, which the quantised coding then stores in fewer bits.
    /// Above about 3 the mean errors start to rise.
    double solverTolerance = 1.0;
    int solverMaxIterations = 5000;
    /// Solves over more unknowns than this (0: no limit) sweep once over spatial blocks of
    /// about this many (Morton order of root cells, each block with max(1, localRings) rings
    /// of overlap, the rest held at its latest value: multiplicative Schwarz): memory stays
    /// that of one block's system (about 2 KB per unknown: 12 bytes per matrix entry while it
    /// is assembled in double, then 8 plus the factor) instead of growing with the volume.
    /// The overlap costs time against one solve of everything, at the same max error.
    /// Results do not depend on the thread count.
    size_t solveBlockSize = 1000000;
    /// The normal matrix is stored in float (assembled in double, then narrowed in place;
    /// products, vectors and the preconditioner stay double) when solverTolerance * tolerance
    /// is at least 1e-5: float rounding (about 1e-7 of each entry) is then far below the
    /// accuracy asked of the solve,
    /// the matrix takes half the memory, and each CG iteration reads 8 instead of 12 bytes per
    /// non-zero; the model moves by far less than the solver's accuracy against a double
    /// assembly. Tighter solves (e.g. exact reproduction tests) always use double.
    bool mixedPrecision = true;
    /// The incomplete-Cholesky preconditioner factorises a copy of the normal matrix without
    /// couplings weaker than this times sqrt(a_ii a_jj): a several times cheaper factorisation
    /// for about twice the CG iterations, so faster solves. 0 keeps every entry.
    double preconditionerDropTolerance = 5e-3;
    /// Compact storage: quantise the control values (see fit/Quantise.h and io/ControlCoding.h).
    /// The fit then aims for fitShare * tolerance, and the quantiser takes what the fit leaves
    /// of the tolerance (at least); the statistics are those of the quantised model, measured
    /// over every sample. Off: the control values stay as solved (lossless storage).
    bool quantise = false;
    double fitShare = 0.8;
    /// A solve whose matrix, preconditioner and vectors would take the process past this many
    /// bytes (counting what it holds already) throws ResourceError before allocating them,
    /// instead of being killed by the system; 0: no limit. Estimated from the pattern's
    /// non-zeros, once they are counted.
    uint64_t maxMemoryBytes = 0;
    bool threaded = true;
    /// Called after each iteration (iteration number from 1, its statistics).
    std::function<void(int, const model::IterationStats&)> progress;
    /// Called with one line of timing detail per phase (the library never prints).
    std::function<void(const std::string&)> log;
    /// Polled between the fit's phases (a phase, such as the local refinement, the element pass
    /// or the preconditioner of a large solve block, can run for many seconds), per CG iteration,
    /// per solve block and per quantisation trial; when it returns true the fit throws
    /// tsvdb::Cancelled. Fits of several attributes at once poll it from their threads, so it
    /// must be thread-safe.
    std::function<bool()> cancel;
};

/// Throws tsvdb::Cancelled when @a opts has a cancel callback that returns true.
void throwIfCancelled(const FitOptions& opts);

/// Sample statistics of a source: count, per-channel min/max, non-finite values.
struct SampleStats {
    uint64_t count = 0;
    double vmin[3] = {0, 0, 0}, vmax[3] = {0, 0, 0};
    uint64_t nonFinite = 0;
    openvdb::Coord firstNonFinite;
    /// The attribute's value range: the largest channel range (> 0).
    double range() const;
};

/// One pass over all samples of @a src. Deterministic. With @a background (one value per
/// channel), the value range includes it: errors are fractions of the range of the volume's
/// values, and the background is one of them (at every voxel that is no sample: the model
/// is the background there), whether or not a sample carries it.
SampleStats sampleStats(const SampleSource& src, const std::vector<double>& background = {});

/// Errors of a model attribute at the samples of @a src (an independent pass).
struct ErrorStats {
    uint64_t samples = 0;
    double maxError = 0, meanError = 0; ///< fractions of @a range, max over channels
    double rmse = 0;                    ///< in value units, over all channels
    std::vector<float> cellMaxError;    ///< per lattice cell, fraction of range
    /// Per lattice cell: sum of the per-sample max-over-channels errors, sum of squared
    /// errors over channels (value units), and sample count.
    std::vector<double> cellSum, cellSq;
    std::vector<uint64_t> cellCount;
};
/// With @a sameAs (one entry per cell of the attribute's lattice) and @a previous: a cell
/// whose entry is c >= 0 has the model values of cell c of the previous measurement (same box,
/// same functions) and takes its statistics from there instead of being evaluated again.
ErrorStats measureError(const model::Attribute& attr, const SampleSource& src, double range,
                        bool threaded = true, const std::vector<int32_t>* sameAs = nullptr,
                        const ErrorStats* previous = nullptr);

/// measureError where the model's error is at most @a tolerance at every sample (the same test
/// as errorWithin's, so maxError <= tolerance then); nothing, stopping early, where it is not.
std::optional<ErrorStats> measureErrorWithin(const model::Attribute& attr, const SampleSource& src, double range,
                                             double tolerance, bool threaded = true);

/// errorWithin visits this many cells of its list alone before the rest in parallel.
constexpr size_t kErrorWithinSerialHead = 256;

/// Whether the model's error (max over channels, fraction of @a range) is at most
/// @a tolerance at every sample of the cells listed. The cells are visited in the order given
/// (with several threads, ranges of the list at once) and the visit stops at the first sample
/// above it, so a model that fails usually fails within the first cells when they are listed
/// by decreasing expected error. The answer does not depend on the order or the thread count;
/// @a visited (the cells evaluated) does where the answer is false and several threads run.
bool errorWithin(const model::Attribute& attr, const SampleSource& src, double range, double tolerance,
                 const std::vector<uint32_t>& cells, bool threaded = true, size_t* visited = nullptr);

/// Mean error per active block of @a blocks (sortedBlocks order), as a fraction of @a range,
/// max over channels; 0 for blocks without samples. Deterministic.
std::vector<float> blockErrors(const model::Attribute& attr, const SampleSource& src, double range,
                               const model::ActiveBlocks& blocks, bool threaded = true);

/// Data-driven refinement, coarse to fine: a leaf of edge h (> @a minCell) is split when the
/// data deviate by more than @a absTolerance, at some sample of the leaf, from the local
/// least-squares fit by uniform cubic B-splines of knot spacing h over the leaf and one leaf
/// width around it (non-samples count as @a background). Smooth regions stay coarse; cells
/// within about one cell width of a sharp feature are split, level by level, so refinement
/// concentrates at interfaces instead of following the ringing of a coarse global fit.
/// Leaves without samples are not split. Deterministic; returns the number of splits. The
/// lattice needs build() (and balance(), if graded) afterwards.
size_t refineByLocalFit(lattice::TLattice& lat, const SampleSource& src, const std::vector<double>& background,
                        double absTolerance, int minCell, bool threaded = true);

/// Widen the bands of finest cells (edge @a minCell) by one cell: a cell of edge 2 minCell next
/// to a finer one is split where the data deviate from its local window fit (refineByLocalFit's
/// test) by more than @a absTolerance (every such cell for 0, as fitAttribute does with
/// FitOptions::widenFinestBands). @a lat must be built; it needs
/// build() (and balance()) again afterwards. Returns the number of splits. Deterministic.
size_t widenFinestBands(lattice::TLattice& lat, const SampleSource& src, const std::vector<double>& background,
                        double absTolerance, int minCell, bool threaded = true);

/// Least-squares solve on a fixed lattice (built). @a guess (anchors x channels) warm-starts
/// the solver; @a valueRange scales FitOptions::solverTolerance. Returns control values,
/// anchor-major.
std::vector<double> solveOnLattice(const lattice::TLattice& lat, const SampleSource& src,
                                   double sigma, const std::vector<double>* guess,
                                   const FitOptions& opts, int* cgIterations = nullptr,
                                   double valueRange = 1.0);

/// The least-squares solve for the anchors in @a free (sorted) only, every other anchor held at
/// its value in @a values (anchors x channels). Returns all control values.
std::vector<double> solveLocally(const lattice::TLattice& lat, const SampleSource& src, double sigma,
                                 const std::vector<double>& values, const std::vector<uint32_t>& free,
                                 const FitOptions& opts, int* cgIterations = nullptr, double valueRange = 1.0);

/// Adaptive fit of one attribute over the domain of @a domainModel: returns the attribute
/// (lattice, control values, fit statistics). The best model found is returned even when the
/// tolerance is not reached (stats.toleranceReached tells). Fits of different attributes may
/// run at the same time (vdb2ts does so for small volumes, where one fit's serial steps then
/// overlap another's parallel ones); each gives the same result for any thread count.
model::Attribute fitAttribute(const std::string& name, const SampleSource& src,
                              const std::vector<double>& background,
                              const model::TSplineVolume& domainModel, const FitOptions& opts);

} // namespace fit
} // namespace tsvdb
