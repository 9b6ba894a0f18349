// SPDX-License-Identifier: Apache-2.0
/// @file NormalEquations.cc
/// @brief The least-squares solve on a fixed lattice: the sparsity pattern, parallel
/// deterministic assembly of the normal equations (entries from separable 1-D terms, plus the
/// elements' right-hand sides and exceptions), and their solve (whole, local, or in spatial
/// blocks).
#include <tsvdb/fit/FitDetail.h>
#include <tsvdb/fit/NormalMatrixDetail.h>
#include <tsvdb/fit/SeparableTerms.h>

#include <tsvdb/Exception.h>
#include <tsvdb/math/BSpline.h>
#include <tsvdb/util/Memory.h>

#include <Eigen/Dense>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <iterator>
#include <limits>
#include <memory>
#include <optional>
#include <string>

#include <tbb/enumerable_thread_specific.h>

#if defined(__GLIBC__)
#include <malloc.h>
#endif

namespace tsvdb {
namespace fit {

using namespace detail;

void detail::returnFreedMemory()
{
#if defined(__GLIBC__)
    malloc_trim(0);
#endif
}

namespace {

/// The data term's weight of a voxel mask's stand-ins (Cursor::dataAt at a position without a
/// sample), against 1 for a sample. They only keep the anchors past the mask's edge from
/// being held by the weak smoothing alone (CG's slowest modes); they are no data, and a
/// leaf's stand-ins (its samples extended along z, y, x) meet those of the next leaf with a
/// jump wherever the mask cuts through material. At full weight the spline follows those
/// jumps into the samples and the fit refines there: a smooth field around the built-in
/// sample's sphere and slab took 202,945 control points for Cd, 14,294 at this weight, and CG
/// needs fewer iterations (built-in sample: 12-13 against 21-25). 0.3 and 0.03 gave larger
/// models on both.
constexpr double kStandInWeight = 0.1;

struct ElementSystem {
    std::vector<uint32_t> anchors;
    Eigen::MatrixXd G; // exact minus separable data Gram, upper triangle
    const Eigen::MatrixXd* Gp = nullptr; // &G, or null where the separable terms are exact
    Eigen::MatrixXd b; // right-hand sides, nA x channels
};

/// Distinct 1-D functions of an element's anchors along one axis: within an element most
/// anchors share their knot vectors, so pieces, tables and moments are computed per distinct
/// function and looked up per anchor.
struct AxisFunctions {
    std::vector<lattice::IntKnots> knots;       // distinct knot vectors
    std::vector<std::array<double, 4>> bern;    // their Bernstein pieces on the element
    std::vector<int> of;                        // anchor -> distinct index
    void build(const TLattice& lat, const std::vector<uint32_t>& anchors, int axis, int32_t lo, int32_t hi,
               math::CubicPieceCache& pieces)
    {
        knots.clear();
        bern.clear();
        of.resize(anchors.size());
        for (size_t i = 0; i < anchors.size(); ++i) {
            const lattice::IntKnots& k = lat.anchors()[anchors[i]].knots[axis];
            // Inline comparison: std::array's operator!= becomes a memcmp call per candidate.
            auto same = [&k](const lattice::IntKnots& o) {
                return o[0] == k[0] && o[1] == k[1] && o[2] == k[2] && o[3] == k[3] && o[4] == k[4];
            };
            size_t u = 0;
            while (u < knots.size() && !same(knots[u])) ++u;
            if (u == knots.size()) {
                knots.push_back(k);
                bern.push_back(pieces.piece(k, lo, hi));
            }
            of[i] = int(u);
        }
    }
    size_t size() const { return knots.size(); }
};

/// elementSystem's working storage, kept from element to element by its caller: fresh
/// vectors and matrices would cost dozens of allocations per element.
struct ElementScratch {
    std::vector<int32_t> pos[3];
    AxisFunctions fn[3];
    math::CubicPieceCache pieces;
    Eigen::MatrixXd T[3], D[3];
    std::vector<double> basis, sum, samples;
    std::vector<uint8_t> has;
};

/// The element's share of the normal equations beyond the separable terms (SeparableTerms):
/// its right-hand sides, and, where the separable data term is not exact (a sample position
/// without data, a stand-in, or a normalised basis), its exact data Gram minus the separable
/// one.
/// @a out.Gp is null for an element whose separable terms are exact.
void elementSystem(const TLattice& lat, const IntBox& eb, const uint32_t* abeg, const uint32_t* aend,
                   SampleSource::Cursor& cur, int ch, ElementSystem& out, ElementScratch& sc)
{
    const IntBox dom = lat.domain();
    out.anchors.assign(abeg, aend);
    const int nA = int(out.anchors.size());
    // The anchors lie in runs scattered over the anchor array: request their knots at once,
    // so that the misses overlap.
    for (uint32_t a : out.anchors) __builtin_prefetch(&lat.anchors()[a].knots);
    auto& pos = sc.pos;
    auto& fn = sc.fn;
    math::CubicPieceCache& pieces = sc.pieces;
    auto& T = sc.T;
    auto& D = sc.D;
    for (int a = 0; a < 3; ++a) {
        axisPositions(eb.lo[a], eb.hi[a], dom.hi[a], pos[a]);
        fn[a].build(lat, out.anchors, a, eb.lo[a], eb.hi[a], pieces);
    }
    // 1-D basis values of the distinct functions at the sample positions: T[a](u, x).
    for (int a = 0; a < 3; ++a) {
        const double w = double(eb.hi[a] - eb.lo[a]);
        T[a].resize(Eigen::Index(fn[a].size()), Eigen::Index(pos[a].size()));
        for (size_t x = 0; x < pos[a].size(); ++x) {
            double bb[4];
            math::bernstein3((pos[a][x] - eb.lo[a]) / w, bb, nullptr, nullptr);
            for (size_t u = 0; u < fn[a].size(); ++u) {
                const auto& c = fn[a].bern[u];
                T[a](Eigen::Index(u), Eigen::Index(x)) = c[0] * bb[0] + c[1] * bb[1] + c[2] * bb[2] + c[3] * bb[3];
            }
        }
    }
    const int* ux = fn[0].of.data();
    const int* uy = fn[1].of.data();
    const int* uz = fn[2].of.data();

    // The basis at every sample position (phi, row-major: position x anchor; unnormalised),
    // its sum W, and the sample where there is one.
    const size_t nx = pos[0].size(), ny = pos[1].size(), nz = pos[2].size();
    const size_t full = nx * ny * nz;
    std::vector<double>& B = sc.basis;
    std::vector<double>& W = sc.sum;
    std::vector<uint8_t>& has = sc.has;
    std::vector<double>& Q = sc.samples;
    B.resize(full * size_t(nA));
    W.resize(full);
    has.resize(full);
    Q.resize(full * size_t(ch));
    size_t ns = 0, nonUnity = 0;
    for (size_t k = 0, p = 0; k < nz; ++k)
        for (size_t j = 0; j < ny; ++j)
            for (size_t i = 0; i < nx; ++i, ++p) {
                double* row = B.data() + p * size_t(nA);
                double w = 0.0;
                for (int a = 0; a < nA; ++a) {
                    const double v = T[0](ux[a], Eigen::Index(i)) * T[1](uy[a], Eigen::Index(j)) *
                                     T[2](uz[a], Eigen::Index(k));
                    row[a] = v;
                    w += v;
                }
                W[p] = w;
                {
                    const Coord c(pos[0][i], pos[1][j], pos[2][k]);
                    double* qp = Q.data() + p * size_t(ch);
                    // 1: a sample; 2: a stand-in (weighted kStandInWeight); 0: no data.
                    has[p] = cur.at(c, qp) ? 1 : cur.dataAt(c, qp) ? 2 : 0;
                }
                if (has[p]) {
                    ++ns;
                    if (std::abs(w - 1.0) > 1e-12 || has[p] == 2) ++nonUnity;
                }
            }
    auto weightOf = [&has](size_t p) { return has[p] == 2 ? kStandInWeight : 1.0; };
    // Right-hand sides: sum over the data of the normalised basis phi = B / W times the datum
    // and its weight.
    out.b.setZero(nA, ch);
    for (size_t p = 0; p < full; ++p) {
        if (!has[p]) continue;
        const double* row = B.data() + p * size_t(nA);
        const double iw = weightOf(p) / W[p];
        for (int c = 0; c < ch; ++c) {
            const double qc = iw * Q[p * size_t(ch) + size_t(c)];
            double* bc = out.b.col(c).data();
            for (int a = 0; a < nA; ++a) bc[a] += row[a] * qc;
        }
    }
    out.Gp = nullptr;
    if (ns == full && nonUnity == 0) return; // the separable terms are exact here
    // The exact data Gram minus the separable one, upper triangle (column i holds rows j <= i,
    // so that the group sum and the scatter, which go by rows of the normal matrix, read it
    // contiguously): the sum over the positions of omega B_i B_j, with omega = w / W^2 - 1 at
    // a datum of weight w (1 for a sample, kStandInWeight for a stand-in), -1 at a position
    // without data.
    out.G.resize(nA, nA);
    for (int i = 0; i < nA; ++i) std::fill_n(out.G.data() + size_t(i) * size_t(nA), i + 1, 0.0);
    // Positions to weight: the ones without data, the stand-ins and the normalised samples.
    // Where they outnumber the data, the exact Gram over the data (phi = B / W, weighted)
    // minus the separable Gram (from the 1-D Grams of the positions) costs less.
    const size_t weighted = (full - ns) + nonUnity;
    // G += omega B B^T at position p (upper triangle).
    auto addWeighted = [&](size_t p, double omega) {
        const double* row = B.data() + p * size_t(nA);
        for (int i = 0; i < nA; ++i) {
            const double wi = omega * row[i];
            double* col = out.G.data() + size_t(i) * size_t(nA);
            for (int j = 0; j <= i; ++j) col[j] += wi * row[j];
        }
    };
    if (weighted > ns) {
        auto gram = [](const Eigen::MatrixXd& X, Eigen::MatrixXd& out) {
            const Eigen::Index n = X.rows(), m = X.cols();
            out.resize(n, n);
            for (Eigen::Index v = 0; v < n; ++v)
                for (Eigen::Index u = v; u < n; ++u) {
                    double acc = 0.0;
                    for (Eigen::Index g = 0; g < m; ++g) acc += X(u, g) * X(v, g);
                    out(u, v) = acc;
                    out(v, u) = acc;
                }
        };
        for (int a = 0; a < 3; ++a) gram(T[a], D[a]);
        for (int i = 0; i < nA; ++i) {
            const double* dx = D[0].col(ux[i]).data();
            const double* dy = D[1].col(uy[i]).data();
            const double* dz = D[2].col(uz[i]).data();
            double* col = out.G.data() + size_t(i) * size_t(nA);
            for (int j = 0; j <= i; ++j) col[j] = -dx[ux[j]] * dy[uy[j]] * dz[uz[j]];
        }
        for (size_t p = 0; p < full; ++p)
            if (has[p]) addWeighted(p, weightOf(p) / (W[p] * W[p]));
    } else {
        for (size_t p = 0; p < full; ++p) {
            if (!has[p]) addWeighted(p, -1.0);
            else if (std::abs(W[p] - 1.0) > 1e-12 || has[p] == 2)
                addWeighted(p, weightOf(p) / (W[p] * W[p]) - 1.0);
        }
    }
    out.Gp = &out.G;
}

/// Sort [b, e) ascending, for input that is almost sorted (CoupledAnchors::nearlySorted): an
/// insertion sort, linear in the size plus the inversions, handing over to std::sort once it
/// has moved more than a few entries per entry.
inline void sortNearlySorted(int32_t* b, int32_t* e)
{
    size_t moves = 0;
    const size_t limit = 4 * size_t(e - b);
    for (int32_t* i = b + 1; i < e; ++i) {
        const int32_t v = *i;
        int32_t* j = i;
        while (j > b && j[-1] > v) {
            *j = j[-1];
            --j;
            ++moves;
        }
        *j = v;
        if (moves > limit) {
            std::sort(b, e);
            return;
        }
    }
}

/// Sparsity pattern of the lower triangle (diagonal included, the last entry of each row) of
/// the normal matrix: anchors a, b are coupled when an element holds both. Only the lower
/// triangle is ever stored: the matrix is symmetric, and products read it once
/// (multiplySymmetric). With @a free, only the free anchors are unknowns: rows and columns are
/// their positions in @a free (@a loc maps an anchor to its position, or -1 for a fixed one),
/// and row r's couplings with fixed anchors are heldAnchors[held[r], held[r + 1]).
void buildPattern(const TLattice& lat, const CoupledAnchors& coupled, bool threaded, LowerMatrix& A,
                  const std::vector<uint32_t>* free, const std::vector<int32_t>& loc, bool floatValues, int channels,
                  uint64_t maxMemory, std::vector<uint32_t>& held, std::vector<uint32_t>& heldAnchors)
{
    const size_t n = free ? free->size() : lat.anchorCount();
    // Columns from @a coupled (forEachCoupled), one pass: fixed chunks of rows (by row count, so the result
    // does not depend on the threads) fill their own trimmed arrays, which are then copied
    // into place and freed one by one. No per-row vectors, whose allocations and doubling
    // capacities held up to twice the pattern, and no counting pass (a
    // second walk over the candidates); the peak, pieces plus the whole, is that of the
    // finished matrix, whose values are allocated after the pieces are gone.
    // With @a free, each row's couplings with fixed anchors are kept too, in the same pass.
    tbb::enumerable_thread_specific<CoupledAnchors::Scratch> scratch;
    auto forEachColumn = [&](size_t i, auto&& f, auto&& g) {
        coupled.forEach(free ? (*free)[i] : i, !free, scratch.local(), [&](uint32_t b) {
            // Free positions keep the anchor order: the lower triangle's columns are b <= a.
            const int32_t c = free ? loc[b] : int32_t(b);
            if (c < 0) g(b);
            else if (size_t(c) <= i) f(c);
        });
    };
    constexpr size_t kRows = 2048;
    const size_t nChunks = (n + kRows - 1) / kRows;
    std::vector<std::vector<int32_t>> pieces(nChunks);
    std::vector<std::vector<uint32_t>> heldPieces(free ? nChunks : 0);
    if (free) held.assign(n + 1, 0);
    A.n = int32_t(n);
    A.outer.assign(n + 1, 0);
    forRange(nChunks, threaded, 1, [&](size_t b, size_t e) {
        std::vector<int32_t> buf;
        for (size_t q = b; q < e; ++q) {
            buf.clear();
            for (size_t i = q * kRows; i < std::min(n, (q + 1) * kRows); ++i) {
                const size_t r0 = buf.size();
                const size_t h0 = free ? heldPieces[q].size() : 0;
                forEachColumn(
                    i, [&buf](int32_t c) { buf.push_back(c); }, [&](uint32_t a) { heldPieces[q].push_back(a); });
                if (free) held[i + 1] = uint32_t(heldPieces[q].size() - h0);
                if (coupled.nearlySorted(free ? (*free)[i] : i)) sortNearlySorted(buf.data() + r0, buf.data() + buf.size());
                else std::sort(buf.begin() + ptrdiff_t(r0), buf.end());
                if (buf.size() == r0 || size_t(buf.back()) != i) // every anchor's support holds an element
                    throw ValueError("internal error: normal matrix row " + std::to_string(i) + " without its diagonal");
                A.outer[i + 1] = int32_t(std::min<size_t>(buf.size() - r0, INT32_MAX)); // the row's length for now
            }
            pieces[q].assign(buf.begin(), buf.end()); // trimmed
        }
    });
    if (free) {
        for (size_t i = 0; i < n; ++i) held[i + 1] += held[i];
        heldAnchors.clear();
        heldAnchors.reserve(held[n]);
        for (auto& piece : heldPieces) {
            heldAnchors.insert(heldAnchors.end(), piece.begin(), piece.end());
            std::vector<uint32_t>().swap(piece);
        }
    }
    int64_t nnz = 0;
    for (size_t i = 0; i < n; ++i) {
        nnz += A.outer[i + 1];
        if (nnz >= INT32_MAX) throw ValueError("normal matrix too large: more than " + std::to_string(INT32_MAX) + " non-zeros");
        A.outer[i + 1] = int32_t(nnz);
    }
    // What the solve allocates from here on, estimated before any of it (the row pieces, about
    // as large as the column indices, are already held): values, the incomplete-Cholesky
    // factor and its pruned copy (up to 0.3 of the non-zeros each), and the solver's vectors.
    if (maxMemory) {
        // Assembly in double (narrowed to float in place for a float matrix), then the solve.
        const double valueBytes = floatValues ? 4.0 : 8.0;
        const double assembly = double(nnz) * 8.0;
        const double solve = double(nnz) * valueBytes + 2.0 * 0.3 * double(nnz) * (valueBytes + 4.0);
        const double needed = std::max(assembly, solve) + 8.0 * double(n) * double(channels) * 8.0;
        util::checkMemory(uint64_t(needed), util::residentBytes(), maxMemory,
                          "the solve for " + std::to_string(n) + " control values (" + std::to_string(nnz) +
                              " non-zeros)",
                          "");
    }
    A.inner.resize(size_t(nnz));
    forRange(nChunks, threaded, 1, [&](size_t b, size_t e) {
        for (size_t q = b; q < e; ++q) {
            std::copy(pieces[q].begin(), pieces[q].end(), A.inner.begin() + A.outer[q * kRows]);
            std::vector<int32_t>().swap(pieces[q]);
        }
    });
    returnFreedMemory(); // the pieces (a few MB each) mostly came from the heap, not from mmap
    // Assembled in double (after the rows are freed), also for a float matrix: an element's
    // correction may cancel most of an entry's separable value (a sample position without a
    // sample), which in float would leave the rounding of the separable value behind.
    A.assignZeros();
}

/// The summed systems of a few neighbouring elements over the union of their anchors, so that
/// the sparse matrix is searched once per group entry instead of once per element entry:
/// neighbouring elements share most anchors (eight 1-voxel elements have 125 anchors between
/// them, 512 entries of their 64 x 64 matrices).
struct GroupSystem {
    std::vector<uint32_t> anchors; ///< sorted union
    Eigen::MatrixXd G;             ///< upper triangle (row <= column) used: column i, row by row of A
    Eigen::MatrixXd b;             ///< anchors x channels
    std::vector<int32_t> at;       ///< scratch: element anchor -> union position
    bool hasMatrix = false;        ///< some element added a matrix (else G is zero)

    /// Start a group over @a sortedUnion (taken; the caller gets the previous union back).
    void reset(std::vector<uint32_t>& sortedUnion, Eigen::Index ch)
    {
        anchors.swap(sortedUnion);
        const Eigen::Index m = Eigen::Index(anchors.size());
        G.resize(m, m);
        hasMatrix = false;
        b.setZero(m, ch);
    }
    void add(const ElementSystem& es)
    {
        const int nA = int(es.anchors.size());
        at.resize(size_t(nA));
        size_t u = 0;
        for (int i = 0; i < nA; ++i) { // both lists sorted
            while (anchors[u] != es.anchors[size_t(i)]) ++u;
            at[size_t(i)] = int32_t(u);
        }
        for (int i = 0; i < nA; ++i) b.row(at[size_t(i)]) += es.b.row(i);
        if (!es.Gp) return;
        if (!hasMatrix) G.setZero();
        hasMatrix = true;
        const Eigen::MatrixXd& E = *es.Gp; // upper triangle
        for (int i = 0; i < nA; ++i) {
            double* gi = G.col(at[size_t(i)]).data();
            const double* ei = E.col(i).data();
            for (int j = 0; j <= i; ++j) gi[at[size_t(j)]] += ei[j];
        }
    }
};

/// Add a group's system to the lower triangle of A and to B.
/// With a local solve (@a loc non-null), rows and columns are positions of free anchors and a
/// fixed anchor's coupling moves to the right-hand side with its value from @a fixedValues.
void scatter(const GroupSystem& gs, LowerMatrix& A, Eigen::MatrixXd& B, const int32_t* loc,
             const std::vector<double>* fixedValues)
{
    const int nA = int(gs.anchors.size());
    const Eigen::MatrixXd& G = gs.G;
    const Eigen::Index ch = gs.b.cols();
    for (int i = 0; i < nA; ++i) {
        const int64_t r = loc ? loc[gs.anchors[size_t(i)]] : int64_t(gs.anchors[size_t(i)]);
        if (r < 0) continue;
        for (Eigen::Index k = 0; k < ch; ++k) B(r, k) += gs.b(i, k);
        if (!gs.hasMatrix) continue;
        const int32_t* cols = A.inner.data() + A.outer[size_t(r)];
        double* vals = A.values() + A.outer[size_t(r)];
        // Both lists are sorted (positions in the free list keep the anchor order): one walk
        // along the row finds the group's columns. It never passes the row's end: the row ends
        // with its diagonal r, and only columns <= r are looked for.
        const int32_t* c = cols;
        for (int j = 0; j < (loc ? nA : i + 1); ++j) {
            const uint32_t aj = gs.anchors[size_t(j)];
            const int32_t col = loc ? loc[aj] : int32_t(aj);
            const double g = j <= i ? G(j, i) : G(i, j);
            if (col < 0) {
                for (Eigen::Index k = 0; k < ch; ++k) B(r, k) -= g * (*fixedValues)[size_t(aj) * size_t(ch) + size_t(k)];
                continue;
            }
            if (col > r) continue;
            // The columns ascend with j and are a large share of the row's: a linear walk. Two
            // anchors of a group need not share an element; then the row lacks the column and
            // their entry is zero.
            while (*c < col) ++c;
            if (*c != col) continue;
            vals[c - cols] += g;
        }
    }
}

/// The cell of the 2-voxel grid that holds an element's lowest corner: elements of up to one
/// voxel are summed in groups of up to eight before they are scattered (GroupSystem), larger
/// ones one by one.
std::array<int32_t, 3> groupCell(const IntBox& eb)
{
    return {eb.lo[0] >> 1, eb.lo[1] >> 1, eb.lo[2] >> 1};
}

/// The least-squares solve on all anchors, or (@a free non-null, sorted) on the free anchors
/// only with every other anchor held at its value in @a guess.
std::vector<double> solveSystem(const TLattice& lat, const SampleSource& src, double sigma,
                                const std::vector<double>* guess, const FitOptions& opts, int* cgIterations,
                                double valueRange, const std::vector<uint32_t>* free)
{
    const int ch = src.channels();
    const size_t nAll = lat.anchorCount();
    const size_t n = free ? free->size() : nAll;
    const bool hasGuess = guess && guess->size() == nAll * size_t(ch);
    if (free && !hasGuess) throw ValueError("a local solve needs values for every anchor");
    std::vector<int32_t> loc;
    if (free) {
        loc.assign(nAll, -1);
        for (size_t i = 0; i < n; ++i) loc[(*free)[i]] = int32_t(i);
    }
    const auto tPattern = Clock::now();
    const bool mixed = opts.mixedPrecision && opts.solverTolerance * opts.tolerance >= kMixedPrecisionStep;
    LowerMatrix A;
    std::vector<uint32_t> held, heldAnchors; // local solve: each row's couplings with held anchors
    {
        const CoupledAnchors coupled(lat, opts.threaded); // the pattern's alone: gone before the assembly
        buildPattern(lat, coupled, opts.threaded, A, free, loc, mixed, ch, opts.maxMemoryBytes, held, heldAnchors);
    }
    throwIfCancelled(opts);
    const auto tAssemble = Clock::now();
    Eigen::MatrixXd B = Eigen::MatrixXd::Zero(int64_t(n), ch);

    // The separable data and thin-plate terms, entry by entry (SeparableTerms): rows in
    // parallel, each entry computed once, so nothing depends on the thread count. In a local
    // solve, a free row's couplings with held anchors move to its right-hand side.
    // Blocks that may hold an element to assemble: all, or (local solve) those a free anchor's
    // support meets. Their anchors are all that a free anchor couples with.
    const size_t nroot = size_t(lat.rootCount());
    std::vector<uint8_t> wanted(nroot, free ? 0 : 1);
    std::vector<uint32_t> nearFree;
    if (free) {
        for (uint32_t a : *free) lat.forEachRootMeeting(lat.support(a), [&](size_t r) { wanted[r] = 1; });
        std::vector<uint8_t> near(nAll, 0);
        for (size_t r = 0; r < nroot; ++r)
            if (wanted[r])
                for (const uint32_t* it = lat.rootAnchorsBegin(r); it != lat.rootAnchorsEnd(r); ++it) near[*it] = 1;
        for (size_t a = 0; a < nAll; ++a)
            if (near[a]) nearFree.push_back(uint32_t(a));
    }
    const SeparableTerms terms(lat, opts.threaded, free ? &nearFree : nullptr);
    std::vector<uint32_t>().swap(nearFree);
    const auto tTerms = Clock::now();
    {
        tbb::enumerable_thread_specific<std::unique_ptr<SeparableTerms::Row>> rows;
        forRange(n, opts.threaded, 1024, [&](size_t b, size_t e) {
            std::unique_ptr<SeparableTerms::Row>& slot = rows.local();
            if (!slot) slot = std::make_unique<SeparableTerms::Row>(terms);
            SeparableTerms::Row& row = *slot;
            double* vals = A.values();
            for (size_t r = b; r < e; ++r) {
                const uint32_t a = free ? (*free)[r] : uint32_t(r);
                row.set(a);
                for (int32_t k = A.outer[r]; k < A.outer[r + 1]; ++k) {
                    const uint32_t c = free ? (*free)[size_t(A.inner[size_t(k)])] : uint32_t(A.inner[size_t(k)]);
                    vals[k] = row.entry(c, sigma);
                }
                if (free)
                    for (uint32_t h = held[r]; h < held[r + 1]; ++h) {
                        const uint32_t c = heldAnchors[h];
                        const double v = row.entry(c, sigma);
                        for (int k = 0; k < ch; ++k)
                            B(int64_t(r), k) -= v * (*guess)[size_t(c) * size_t(ch) + size_t(k)];
                    }
            }
        });
    }
    const auto tSeparable = Clock::now();
    std::atomic<size_t> elementsCounted{0}, exceptionalCounted{0};

    // The elements' shares (right-hand sides, and corrections where the separable data term is
    // not exact), by spatial block of one root cell: all elements, or those in the
    // support of a free anchor. A basis function's support is at most four root cells wide,
    // so blocks of one colour (block coordinates equal modulo 5) share no anchor and are
    // assembled in parallel; every matrix entry still sums its contributions in a fixed order
    // (colours in turn, a block's elements in order). The elements come from the cells' cuts
    // (the lattice needs no element anchor lists, whose memory grows with the anchors of
    // every element): cells in order,
    // a cell's elements x fastest, as the lattice numbers them.
    struct ElementRef {
        IntBox box;
        uint32_t cell;
        uint32_t index; // the element's index, with element anchor lists; else 1 for a whole cell
    };
    // Without element anchor lists, a block's cell anchor lists are made for it (not kept by
    // the lattice, which may be shared): then only the blocks in progress hold theirs.
    using CellLists = lattice::TLattice::RootCellLists;
    auto elementAnchors = [&lat](const ElementRef& r, const CellLists& lists, std::vector<uint32_t>& scratch) {
        if (lat.hasElementAnchors())
            return std::make_pair(lat.elementAnchorsBegin(r.index), lat.elementAnchorsEnd(r.index));
        return lat.cellElementAnchors(r.cell, r.box, r.index != 0, lists, scratch);
    };
    // A block's elements (and its cell lists), made when it is assembled.
    auto listElements = [&](size_t r, std::vector<ElementRef>& list, CellLists& lists,
                            std::array<std::vector<int32_t>, 3>& cuts, std::vector<uint32_t>& scratch) {
        list.clear();
        if (!lat.hasElementAnchors()) lat.makeRootCellLists(r, lists);
        for (size_t c = lat.rootCells(r).first; c < lat.rootCells(r).second; ++c) {
            if (lat.hasElementAnchors()) lat.cellCuts(c, cuts);
            else lat.cellCuts(c, lists, cuts);
            const bool whole = cuts[0].size() == 2 && cuts[1].size() == 2 && cuts[2].size() == 2;
            uint32_t index = lat.hasElementAnchors() ? lat.cellElements(c).firstElement : 0;
            for (size_t k = 0; k + 1 < cuts[2].size(); ++k)
                for (size_t j = 0; j + 1 < cuts[1].size(); ++j)
                    for (size_t i = 0; i + 1 < cuts[0].size(); ++i, ++index) {
                        ElementRef er;
                        er.box = IntBox{Coord(cuts[0][i], cuts[1][j], cuts[2][k]),
                                        Coord(cuts[0][i + 1], cuts[1][j + 1], cuts[2][k + 1])};
                        er.cell = uint32_t(c);
                        er.index = lat.hasElementAnchors() ? index : uint32_t(whole);
                        if (free) {
                            const auto an = elementAnchors(er, lists, scratch);
                            bool any = false;
                            for (const uint32_t* it = an.first; it != an.second && !any; ++it) any = loc[*it] >= 0;
                            if (!any) continue;
                        }
                        list.push_back(er);
                    }
        }
        // Within a block, elements by group cell (then in order), so that groups are consecutive.
        std::stable_sort(list.begin(), list.end(),
                         [](const ElementRef& a, const ElementRef& b) { return groupCell(a.box) < groupCell(b.box); });
    };
    constexpr int kPeriod = 5, kColours = kPeriod * kPeriod * kPeriod;
    std::vector<size_t> byColour[kColours];
    for (size_t r = 0; r < nroot; ++r) {
        if (!wanted[r]) continue;
        int colour = 0;
        for (int ax = 2; ax >= 0; --ax)
            colour = colour * kPeriod + (lat.rootBox(r).lo[ax] - lat.origin()[ax]) / lat.rootSize() % kPeriod;
        byColour[colour].push_back(r);
    }
    std::vector<uint8_t>().swap(wanted);
    // Blocks with more cells first: the threads take blocks as they finish, and each colour
    // waits for its slowest block (blocks of a colour touch disjoint entries, so the order
    // changes nothing).
    for (auto& list : byColour)
        std::stable_sort(list.begin(), list.end(), [&](size_t a, size_t b) {
            const auto ca = lat.rootCells(a), cb = lat.rootCells(b);
            return ca.second - ca.first > cb.second - cb.first;
        });
    tbb::enumerable_thread_specific<ElementScratch> scratches;
    for (int colour = 0; colour < kColours; ++colour) {
        const auto& list = byColour[colour];
        forRange(list.size(), opts.threaded, 1, [&](size_t b, size_t e) {
            auto cur = src.cursor();
            ElementSystem es;
            GroupSystem gs;
            std::vector<uint32_t> un, tmp;
            ElementScratch& scratch0 = scratches.local();
            std::vector<uint32_t> scratch[8];
            std::pair<const uint32_t*, const uint32_t*> anchorsOf[8];
            std::vector<ElementRef> els;
            CellLists lists;
            std::array<std::vector<int32_t>, 3> cuts;
            size_t nElements = 0, nExceptional = 0;
            for (size_t i = b; i < e; ++i) {
                listElements(list[i], els, lists, cuts, scratch[0]);
                for (size_t g0 = 0, g1; g0 < els.size(); g0 = g1) {
                    // A group: consecutive elements (sorted by group cell) of one group cell.
                    const auto key = groupCell(els[g0].box);
                    for (g1 = g0 + 1; g1 < els.size() && groupCell(els[g1].box) == key; ++g1) {}
                    un.clear();
                    for (size_t k = g0; k < g1; ++k) {
                        anchorsOf[k - g0] = elementAnchors(els[k], lists, scratch[k - g0]);
                        tmp.clear();
                        std::set_union(un.begin(), un.end(), anchorsOf[k - g0].first, anchorsOf[k - g0].second,
                                       std::back_inserter(tmp));
                        un.swap(tmp);
                    }
                    gs.reset(un, ch);
                    for (size_t k = g0; k < g1; ++k) {
                        elementSystem(lat, els[k].box, anchorsOf[k - g0].first, anchorsOf[k - g0].second, *cur, ch,
                                      es, scratch0);
                        gs.add(es);
                        ++nElements;
                        if (es.Gp) ++nExceptional;
                    }
                    scatter(gs, A, B, free ? loc.data() : nullptr, guess);
                }
            }
            elementsCounted += nElements;
            exceptionalCounted += nExceptional;
        });
    }
    // A tiny ridge keeps anchors without samples or curvature (sigma = 0) well posed. (Once
    // narrowed to float it only survives where the diagonal is zero, which is where it is needed.)
    {
        double* vals = A.values();
        double diag = 0.0; // the diagonal is the last entry of each row
        for (size_t r = 0; r < n; ++r) diag += vals[size_t(A.outer[r + 1] - 1)];
        const double ridge = 1e-12 * std::max(diag / double(std::max<size_t>(n, 1)), 1e-300);
        for (size_t r = 0; r < n; ++r) vals[size_t(A.outer[r + 1] - 1)] += ridge;
    }
    if (mixed) A.narrowToFloat();
    throwIfCancelled(opts);

    PrunedIncompleteCholesky ic;
    ic.setDropTolerance(opts.preconditionerDropTolerance);
    const auto tFactor = Clock::now();
    std::optional<RowOperator> op;
    op.emplace(A.single ? RowOperator::ofFloat(A) : RowOperator(A));
    ic.factorise(A, opts.threaded);
    throwIfCancelled(opts);
    returnFreedMemory(); // the factorisation's row structure and the copy of the pruned values
    Eigen::MatrixXd X = Eigen::MatrixXd::Zero(int64_t(n), ch);
    if (hasGuess)
        for (size_t i = 0; i < n; ++i) {
            const size_t a = free ? (*free)[i] : i;
            for (int c = 0; c < ch; ++c) X(int64_t(i), c) = (*guess)[a * size_t(ch) + size_t(c)];
        }
    const auto tSolve = Clock::now();
    const double stepTol = opts.solverTolerance * opts.tolerance * valueRange;
    const int iters = solveMultiCG(*op, ic, B, X, stepTol, opts.solverMaxIterations, opts.threaded, opts.cancel);
    if (cgIterations) *cgIterations = iters;
    if (opts.log) {
        Eigen::MatrixXd AX;
        std::vector<double> scratch;
        multiplySymmetric(*op, X, AX, scratch, opts.threaded);
        char line[512];
        std::snprintf(line, sizeof(line),
                      "%s: %zu unknowns, %ld non-zeros; pattern %.2f s, separable terms %.2f s (tables %.2f s), "
                      "elements %.2f s (%zu, %zu exceptional), "
                      "preconditioner %.2f s (%ld entries, shift %.3g, %d attempts, %zu levels), "
                      "%d CG iterations %.2f s (%s matrix, %zu product blocks), "
                      "relative residual %.2g",
                      free ? "local solve" : "solve", n, long(A.nonZeros()),
                      std::chrono::duration<double>(tAssemble - tPattern).count(),
                      std::chrono::duration<double>(tSeparable - tAssemble).count(),
                      std::chrono::duration<double>(tTerms - tAssemble).count(),
                      std::chrono::duration<double>(tFactor - tSeparable).count(), elementsCounted.load(),
                      exceptionalCounted.load(),
                      std::chrono::duration<double>(tSolve - tFactor).count(), long(ic.outer()[ic.size()]), ic.info().shift,
                      ic.info().attempts, ic.info().levels, iters,
                      std::chrono::duration<double>(Clock::now() - tSolve).count(), mixed ? "float" : "double",
                      op->blocks.size() - 1,
                      (B - AX).norm() / std::max(B.norm(), 1e-300));
        opts.log(line);
    }
    std::vector<double> out = free ? *guess : std::vector<double>(n * size_t(ch));
    for (size_t i = 0; i < n; ++i) {
        const size_t a = free ? (*free)[i] : i;
        for (int c = 0; c < ch; ++c) out[a * size_t(ch) + size_t(c)] = X(int64_t(i), c);
    }
    return out;
}

} // namespace

/// A solve over more unknowns than FitOptions::solveBlockSize, as one sweep of block solves
/// (multiplicative Schwarz): the unknowns (all anchors, or @a free) in Morton order of their
/// root cell, cut into ceil(n / solveBlockSize) runs of equal size; each run is solved with
/// max(1, localRings) rings of coupled neighbours among the unknowns around it, everything
/// else held at its latest value. Later blocks start from the earlier blocks' values, so an
/// overlap is solved again with both sides fitted. Memory is that of one block's system.
std::vector<double> detail::solveInBlocks(const TLattice& lat, const SampleSource& src, double sigma,
                                          const std::vector<double>& guess, const FitOptions& opts,
                                          double valueRange, const std::vector<uint32_t>* free)
{
    const size_t nAll = lat.anchorCount();
    const size_t n = free ? free->size() : nAll;
    if (opts.solveBlockSize == 0 || n <= opts.solveBlockSize)
        return solveSystem(lat, src, sigma, &guess, opts, nullptr, valueRange, free);
    std::vector<uint8_t> isUnknown(nAll, free ? 0 : 1);
    if (free)
        for (uint32_t a : *free) isUnknown[a] = 1;
    // Morton code of the root cell holding each unknown's position (clamped into the domain).
    auto spread = [](uint64_t v) {
        v &= 0x1fffff;
        v = (v | v << 32) & 0x1f00000000ffffULL;
        v = (v | v << 16) & 0x1f0000ff0000ffULL;
        v = (v | v << 8) & 0x100f00f00f00f00fULL;
        v = (v | v << 4) & 0x10c30c30c30c30c3ULL;
        v = (v | v << 2) & 0x1249249249249249ULL;
        return v;
    };
    std::vector<std::pair<uint64_t, uint32_t>> order;
    order.reserve(n);
    for (size_t a = 0; a < nAll; ++a) {
        if (!isUnknown[a]) continue;
        uint64_t key = 0;
        for (int ax = 0; ax < 3; ++ax) {
            const int32_t rc = std::clamp((lat.anchors()[a].position[ax] - lat.origin()[ax]) / lat.rootSize(), 0,
                                          lat.rootCounts()[ax] - 1);
            key |= spread(uint64_t(rc)) << ax;
        }
        order.emplace_back(key, uint32_t(a));
    }
    std::sort(order.begin(), order.end());
    const size_t blocks = (n + opts.solveBlockSize - 1) / opts.solveBlockSize;
    if (opts.log) {
        char line[160];
        std::snprintf(line, sizeof(line), "%zu unknowns: solved in %zu blocks of about %zu, %d ring(s) of overlap", n,
                      blocks, (n + blocks - 1) / blocks, std::max(1, opts.localRings));
        opts.log(line);
    }
    std::vector<double> values = guess;
    std::vector<uint8_t> inBlock(nAll, 0);
    for (size_t k = 0; k < blocks; ++k) {
        std::vector<uint32_t> blockFree;
        for (size_t i = n * k / blocks; i < n * (k + 1) / blocks; ++i) {
            inBlock[order[i].second] = 1;
            blockFree.push_back(order[i].second);
        }
        // The ring grows only from the block's anchors that can couple with an unknown outside
        // it: the same ring as from the whole block, for a fraction of the coupling queries.
        auto outside = [&](uint32_t b) { return isUnknown[b] && !inBlock[b]; };
        growRings(
            lat, blockBoundary(lat, blockFree, outside, opts.threaded), std::max(1, opts.localRings), opts.threaded,
            outside,
            [&](uint32_t b) {
                if (!outside(b)) return false;
                inBlock[b] = 1;
                blockFree.push_back(b);
                return true;
            },
            [] { return false; });
        std::sort(blockFree.begin(), blockFree.end());
        for (uint32_t a : blockFree) inBlock[a] = 0;
        throwIfCancelled(opts);
        values = solveSystem(lat, src, sigma, &values, opts, nullptr, valueRange, &blockFree);
    }
    return values;
}

std::vector<double> solveOnLattice(const TLattice& lat, const SampleSource& src, double sigma,
                                   const std::vector<double>* guess, const FitOptions& opts, int* cgIterations,
                                   double valueRange)
{
    return solveSystem(lat, src, sigma, guess, opts, cgIterations, valueRange, nullptr);
}

std::vector<double> solveLocally(const TLattice& lat, const SampleSource& src, double sigma,
                                 const std::vector<double>& values, const std::vector<uint32_t>& free,
                                 const FitOptions& opts, int* cgIterations, double valueRange)
{
    return solveSystem(lat, src, sigma, &values, opts, cgIterations, valueRange, &free);
}

} // namespace fit
} // namespace tsvdb
