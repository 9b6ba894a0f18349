// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/fit/Fitter.h>
#include <tsvdb/fit/Quantise.h>
#include <tsvdb/fit/IncompleteCholesky.h>
#include <tsvdb/fit/Kernels.h>

#include <tsvdb/Exception.h>
#include <tsvdb/math/BSpline.h>

#include <Eigen/Dense>
#include <Eigen/IterativeLinearSolvers>
#include <Eigen/Sparse>
#include <tsvdb/util/Parallel.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#if defined(__GLIBC__)
#include <malloc.h>
#endif
#include <cstring>
#include <iterator>
#include <limits>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <type_traits>
#include <unordered_map>

#include <tbb/enumerable_thread_specific.h>

namespace tsvdb {
namespace fit {

namespace {

using Clock = std::chrono::steady_clock;
using lattice::Coord;
using lattice::IntBox;
using lattice::TLattice;
/// The lower triangle (diagonal last in each row) of the symmetric normal matrix, row-major.
/// Its values are double, or with mixed precision float from the start: the assembly sums
/// each entry's element contributions into float (in a fixed order), which holds the matrix at
/// half the memory and leaves no transient double copy.
struct LowerMatrix {
    int32_t n = 0;
    std::vector<int32_t> outer; ///< n + 1 row starts
    std::vector<int32_t> inner; ///< columns, ascending per row
    std::vector<double> values;
    std::vector<float> floatValues;
    bool single = false; ///< the values are floatValues (else values)
    int32_t rows() const { return n; }
    int64_t nonZeros() const { return int64_t(inner.size()); }
};

using util::forRange;

/// Mixed precision (FitOptions::mixedPrecision) applies when the requested CG step accuracy,
/// as a fraction of the value range, is at least this: float's relative rounding of the matrix
/// entries (6e-8) then stays orders of magnitude below the accuracy asked of the solve.
constexpr double kMixedPrecisionStep = 1e-5;

/// Integer sample positions of a box along one axis: lo..hi-1, plus hi on the domain's upper face.
void axisPositions(int32_t lo, int32_t hi, int32_t domainHi, std::vector<int32_t>& out)
{
    out.clear();
    for (int32_t x = lo; x < hi; ++x) out.push_back(x);
    if (hi == domainHi) out.push_back(hi);
}

/// Gauss-Legendre, 4 points on [0, 1]: exact for polynomials of degree <= 7.
const double kGaussX[4] = {0.0694318442029737, 0.3300094782075719, 0.6699905217924281, 0.9305681557970263};
const double kGaussW[4] = {0.1739274225687269, 0.3260725774312731, 0.3260725774312731, 0.1739274225687269};

struct ElementSystem {
    std::vector<uint32_t> anchors;
    Eigen::MatrixXd G; // data Gram + sigma * thin-plate (when not cached), upper triangle
    const Eigen::MatrixXd* Gp = nullptr; // the element's matrix: &G or a cache entry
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

/// Local matrices of fully sampled polynomial elements by configuration: such a matrix depends
/// only on the element's extent, its sample counts and its anchors' knots relative to it, and
/// in uniformly refined regions most elements share one configuration. A cached matrix is the
/// one the computation gives, so results do not depend on which thread filled the cache.
struct ElementCache {
    std::unordered_map<std::string, Eigen::MatrixXd> map;
    std::string key;
};

/// elementSystem's working storage, kept from element to element by its caller: fresh
/// vectors and matrices would cost dozens of allocations per element.
struct ElementScratch {
    std::vector<int32_t> pos[3];
    AxisFunctions fn[3];
    math::CubicPieceCache pieces;
    Eigen::MatrixXd T[3], D[3], M[3][3], F[3];
};

/// Local normal equations of the element with box @a eb and anchors [abeg, aend) (ascending).
void elementSystem(const TLattice& lat, const IntBox& eb, const uint32_t* abeg, const uint32_t* aend,
                   SampleSource::Cursor& cur, int ch, double sigma, ElementSystem& out, Eigen::MatrixXd& phi,
                   Eigen::MatrixXd& q, ElementCache* cache, ElementScratch& sc)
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
    auto& M = sc.M;
    auto& F = sc.F;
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

    // Samples of the element.
    const size_t nx = pos[0].size(), ny = pos[1].size(), nz = pos[2].size();
    const size_t full = nx * ny * nz;
    phi.resize(Eigen::Index(full), nA);
    q.resize(Eigen::Index(full), ch);
    size_t ns = 0;
    bool unity = true;
    double vals[3];
    for (size_t k = 0; k < nz; ++k)
        for (size_t j = 0; j < ny; ++j)
            for (size_t i = 0; i < nx; ++i) {
                if (!cur.at(Coord(pos[0][i], pos[1][j], pos[2][k]), vals)) continue;
                double w = 0.0;
                for (int a = 0; a < nA; ++a) {
                    const double v = T[0](ux[a], Eigen::Index(i)) * T[1](uy[a], Eigen::Index(j)) *
                                     T[2](uz[a], Eigen::Index(k));
                    phi(Eigen::Index(ns), a) = v;
                    w += v;
                }
                if (std::abs(w - 1.0) > 1e-12) unity = false;
                const double iw = 1.0 / w;
                for (int a = 0; a < nA; ++a) phi(Eigen::Index(ns), a) *= iw;
                for (int c = 0; c < ch; ++c) q(Eigen::Index(ns), c) = vals[c];
                ++ns;
            }

    const auto P = phi.topRows(Eigen::Index(ns));
    out.b.noalias() = P.transpose() * q.topRows(Eigen::Index(ns));
    // Fully sampled and polynomial: the data Gram is the product of 1-D Grams (separable).
    const bool separable = ns == full && unity;
    std::string* key = nullptr;
    if (separable && cache) {
        std::string& k = cache->key;
        k.clear();
        auto put = [&k](int32_t v) { k.append(reinterpret_cast<const char*>(&v), sizeof(v)); };
        for (int a = 0; a < 3; ++a) {
            put(eb.hi[a] - eb.lo[a]);
            put(int32_t(pos[a].size()));
        }
        // The matrix is a function of the distinct 1-D functions and which one each anchor uses.
        for (int a = 0; a < 3; ++a) {
            put(int32_t(fn[a].size()));
            for (const auto& kv : fn[a].knots)
                for (int32_t t : kv) put(t - eb.lo[a]);
            for (int i = 0; i < nA; ++i) k.push_back(char(fn[a].of[size_t(i)]));
        }
        const auto it = cache->map.find(k);
        if (it != cache->map.end()) {
            out.Gp = &it->second;
            return;
        }
        key = &k;
    }
    // Symmetric Gram X X^T of the rows of a small matrix, summed in column order.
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
    if (separable)
        for (int a = 0; a < 3; ++a) gram(T[a], D[a]);
    out.G.resize(nA, nA);
    if (!separable && ns > 0) {
        out.G.setZero();
        out.G.selfadjointView<Eigen::Upper>().rankUpdate(P.transpose());
    }

    // Exact thin-plate integral of the numerator: 1-D moments of the distinct functions.
    // M[axis][derivative order] = int f^(d)_u f^(d)_v
    if (sigma > 0.0)
        for (int a = 0; a < 3; ++a) {
            const double h = double(eb.hi[a] - eb.lo[a]);
            const Eigen::Index nu = Eigen::Index(fn[a].size());
            for (int d = 0; d < 3; ++d) F[d].resize(nu, 4);
            for (int g = 0; g < 4; ++g) {
                double bb[4], db[4], ddb[4];
                math::bernstein3(kGaussX[g], bb, db, ddb);
                const double sw = std::sqrt(kGaussW[g] * h);
                for (Eigen::Index u = 0; u < nu; ++u) {
                    const auto& c = fn[a].bern[size_t(u)];
                    F[0](u, g) = sw * (c[0] * bb[0] + c[1] * bb[1] + c[2] * bb[2] + c[3] * bb[3]);
                    F[1](u, g) = sw * (c[0] * db[0] + c[1] * db[1] + c[2] * db[2] + c[3] * db[3]) / h;
                    F[2](u, g) = sw * (c[0] * ddb[0] + c[1] * ddb[1] + c[2] * ddb[2] + c[3] * ddb[3]) / (h * h);
                }
            }
            for (int d = 0; d < 3; ++d) gram(F[d], M[a][d]);
        }

    // One pass over the upper triangle (the only part read; column i holds rows j <= i, so
    // that the group sum and the scatter, which go by rows of the normal matrix, read it
    // contiguously): data Gram (separable case) + sigma * thin-plate. Per column i, the columns
    // of the (symmetric) 1-D tables it reads are contiguous (column-major), so the inner loop
    // indexes short arrays directly.
    const bool tp = sigma > 0.0;
    for (int i = 0; i < nA; ++i) {
        const int xi = ux[i], yi = uy[i], zi = uz[i];
        const double* dx = separable ? D[0].col(xi).data() : nullptr;
        const double* dy = separable ? D[1].col(yi).data() : nullptr;
        const double* dz = separable ? D[2].col(zi).data() : nullptr;
        const double *mx0 = nullptr, *mx1 = nullptr, *mx2 = nullptr, *my0 = nullptr, *my1 = nullptr, *my2 = nullptr,
                     *mz0 = nullptr, *mz1 = nullptr, *mz2 = nullptr;
        if (tp) {
            mx0 = M[0][0].col(xi).data(), mx1 = M[0][1].col(xi).data(), mx2 = M[0][2].col(xi).data();
            my0 = M[1][0].col(yi).data(), my1 = M[1][1].col(yi).data(), my2 = M[1][2].col(yi).data();
            mz0 = M[2][0].col(zi).data(), mz1 = M[2][1].col(zi).data(), mz2 = M[2][2].col(zi).data();
        }
        double* col = out.G.data() + size_t(i) * size_t(nA);
        for (int j = 0; j <= i; ++j) {
            const int xj = ux[j], yj = uy[j], zj = uz[j];
            double v = separable ? dx[xj] * dy[yj] * dz[zj] : (ns > 0 ? col[j] : 0.0);
            if (tp) {
                const double x0 = mx0[xj], x1 = mx1[xj], x2 = mx2[xj];
                const double y0 = my0[yj], y1 = my1[yj], y2 = my2[yj];
                const double z0 = mz0[zj], z1 = mz1[zj], z2 = mz2[zj];
                v += sigma * (x2 * y0 * z0 + x0 * y2 * z0 + x0 * y0 * z2 +
                              2.0 * (x1 * y1 * z0 + x1 * y0 * z1 + x0 * y1 * z1));
            }
            col[j] = v;
        }
    }
    out.Gp = &out.G;
    if (key) {
        if (cache->map.size() >= 256) cache->map.clear();
        out.Gp = &cache->map.emplace(*key, out.G).first->second;
    }
}

/// Per-axis operators of a local least-squares fit by uniform cubic B-splines of knot spacing
/// h over a window of the cell and a margin of r samples on either side (m = h + 2r + 1
/// samples). The six basis functions centred at -2h .. 3h (cell coordinates) cover it for
/// r <= h.
struct WindowOperator {
    int h = 0, r = 0, m = 0;
    Eigen::MatrixXd W;  ///< 6 x m: coefficients from window samples, (V^T V)^-1 V^T
    Eigen::MatrixXd Vc; ///< (h + 1) x 6: values at the cell's own samples (window r..r+h)
    WindowOperator(int cell, int margin) : h(cell), r(margin), m(cell + 2 * margin + 1)
    {
        Eigen::MatrixXd V(m, 6);
        for (int i = 0; i < m; ++i)
            for (int j = 0; j < 6; ++j) {
                const double c = double(j - 2);
                V(i, j) = math::evalCubicBasis({c - 2, c - 1, c, c + 1, c + 2}, double(i - r) / double(h)).value;
            }
        const Eigen::MatrixXd G = V.transpose() * V;
        W = G.ldlt().solve(V.transpose());
        Vc = V.middleRows(r, h + 1);
    }
};

/// Largest deviation, over the samples of the cell at @a lo and channels, of the data from
/// the window fit of @a op. Non-samples in the window count as the background (the model is
/// the background there). Returns -1 when the cell holds no sample.
struct WindowScratch {
    std::vector<double> q, t1, t2, e1, e2;
};

double windowResidual(const WindowOperator& op, const Coord& lo, SampleSource::Cursor& cur, int ch,
                      const std::vector<double>& background, WindowScratch& ws)
{
    std::vector<double>& q = ws.q;
    std::vector<double>& t1 = ws.t1;
    std::vector<double>& t2 = ws.t2;
    std::vector<double>& e1 = ws.e1;
    std::vector<double>& e2 = ws.e2;
    const int h = op.h, m = op.m, r = op.r;
    const size_t m3 = size_t(m) * size_t(m) * size_t(m);
    q.resize(m3 * size_t(ch));
    double v[3];
    bool any = false;
    size_t idx = 0;
    for (int k = 0; k < m; ++k)
        for (int j = 0; j < m; ++j)
            for (int i = 0; i < m; ++i, ++idx) {
                const bool s = cur.at(Coord(lo[0] - r + i, lo[1] - r + j, lo[2] - r + k), v);
                if (s && i >= r && i <= r + h && j >= r && j <= r + h && k >= r && k <= r + h) any = true;
                for (int c = 0; c < ch; ++c) q[size_t(c) * m3 + idx] = s ? v[c] : background[size_t(c)];
            }
    if (!any) return -1.0;
    double worst = 0.0;
    const Eigen::MatrixXd& W = op.W;
    const Eigen::MatrixXd& Vc = op.Vc;
    const int n = h + 1;
    t1.resize(size_t(m) * size_t(m) * 6);
    t2.resize(size_t(m) * 36);
    e1.resize(size_t(n) * 36);
    e2.resize(size_t(n) * size_t(n) * 6);
    for (int c = 0; c < ch; ++c) {
        const double* Q = q.data() + size_t(c) * m3;
        // Coefficients: contract x, then y, then z with W.
        for (int kj = 0; kj < m * m; ++kj)
            for (int a = 0; a < 6; ++a) {
                double s = 0.0;
                for (int i = 0; i < m; ++i) s += W(a, i) * Q[size_t(kj) * size_t(m) + size_t(i)];
                t1[size_t(kj) * 6 + size_t(a)] = s;
            }
        for (int k = 0; k < m; ++k)
            for (int b = 0; b < 6; ++b)
                for (int a = 0; a < 6; ++a) {
                    double s = 0.0;
                    for (int j = 0; j < m; ++j) s += W(b, j) * t1[(size_t(k) * size_t(m) + size_t(j)) * 6 + size_t(a)];
                    t2[(size_t(k) * 6 + size_t(b)) * 6 + size_t(a)] = s;
                }
        double C[216];
        for (int g = 0; g < 6; ++g)
            for (int ba = 0; ba < 36; ++ba) {
                double s = 0.0;
                for (int k = 0; k < m; ++k) s += W(g, k) * t2[size_t(k) * 36 + size_t(ba)];
                C[g * 36 + ba] = s;
            }
        // Values at the cell's samples: expand z, then y, then x with Vc.
        for (int z = 0; z < n; ++z)
            for (int ba = 0; ba < 36; ++ba) {
                double s = 0.0;
                for (int g = 0; g < 6; ++g) s += Vc(z, g) * C[g * 36 + ba];
                e1[size_t(z) * 36 + size_t(ba)] = s;
            }
        for (int z = 0; z < n; ++z)
            for (int y = 0; y < n; ++y)
                for (int a = 0; a < 6; ++a) {
                    double s = 0.0;
                    for (int b = 0; b < 6; ++b) s += Vc(y, b) * e1[size_t(z) * 36 + size_t(b) * 6 + size_t(a)];
                    e2[(size_t(z) * size_t(n) + size_t(y)) * 6 + size_t(a)] = s;
                }
        for (int z = 0; z < n; ++z)
            for (int y = 0; y < n; ++y)
                for (int x = 0; x < n; ++x) {
                    double s = 0.0;
                    for (int a = 0; a < 6; ++a) s += Vc(x, a) * e2[(size_t(z) * size_t(n) + size_t(y)) * 6 + size_t(a)];
                    const size_t qi = (size_t(z + r) * size_t(m) + size_t(y + r)) * size_t(m) + size_t(x + r);
                    worst = std::max(worst, std::abs(Q[qi] - s));
                }
    }
    return worst;
}

/// Hand the heap's free pages back to the system (glibc keeps freed blocks below its mmap
/// threshold, which rises with use, so the transient pieces of a pass would otherwise stay
/// resident beside the structures that follow: 0.4 GB at d=256).
void returnFreedMemory()
{
#if defined(__GLIBC__)
    malloc_trim(0);
#endif
}

/// f(b) for every anchor b coupled with anchor a (b <= a only, with @a lowerOnly), a itself
/// included: those sharing an element with a. Anchors a and b share an element exactly when
/// their open support boxes overlap: an element is never cut by the knots of an anchor
/// covering its cell, so an element meeting both supports lies in both, and an overlap holds
/// the interior of an element. The candidates b are in the anchor lists of the roots a's
/// support meets; b is taken in the root holding the low corner of the overlap only, so once
/// (and without a seen array). Needs no element anchor lists.
template <typename F> void forEachCoupled(const TLattice& lat, size_t a, bool lowerOnly, F&& f)
{
    const lattice::IntBox& sa = lat.support(a);
    const int32_t rs = lat.rootSize();
    lat.forEachRootMeeting(sa, [&](size_t root) {
        // The root's box: the overlap's low corner lies inside the domain and below its upper
        // faces, so "in the root's half-open box" is rootIndexAt(lo) == root, without divisions.
        const lattice::Coord rlo = lat.rootBox(root).lo;
        for (const uint32_t* it = lat.rootAnchorsBegin(root); it != lat.rootAnchorsEnd(root); ++it) {
            if (lowerOnly && *it > a) break; // root lists ascend
            const lattice::IntBox& sb = lat.support(*it);
            bool take = true;
            for (int ax = 0; ax < 3; ++ax) {
                const int32_t lo = std::max(sa.lo[ax], sb.lo[ax]);
                take = take && lo < std::min(sa.hi[ax], sb.hi[ax]) && lo >= rlo[ax] && lo < rlo[ax] + rs;
            }
            if (take) f(*it);
        }
    });
}

/// Grow @a rings rings of coupled anchors (forEachCoupled) around @a frontier: take(b) decides
/// whether anchor b joins (and records it), returning whether it did; each ring's new anchors
/// are the next one's frontier. Stops early once stop() holds. The coupled anchors of the
/// frontier are found in parallel (chunks of it, each keeping those that @a candidate, read
/// only, admits, each once); take() then runs serially over them, chunk by chunk, and stop()
/// is checked after each wave of chunks.
/// A ring is the same set as a serial pass gives, whatever the thread count (only the order of
/// the anchors within a ring may differ from it).
template <typename Candidate, typename Take, typename Stop>
void growRings(const TLattice& lat, std::vector<uint32_t> frontier, int rings, bool threaded, Candidate&& candidate,
               Take&& take, Stop&& stop)
{
    constexpr size_t kChunk = 2048, kWave = 32; // stop() is checked after each wave of chunks
    tbb::enumerable_thread_specific<std::vector<uint64_t>> stamps;
    uint64_t stampBase = 0; // one per ring: chunk numbers restart
    std::vector<uint32_t> next;
    std::vector<std::vector<uint32_t>> found;
    for (int ring = 0; ring < rings && !frontier.empty() && !stop(); ++ring) {
        next.clear();
        const size_t chunks = (frontier.size() + kChunk - 1) / kChunk;
        found.assign(chunks, {});
        ++stampBase;
        for (size_t w0 = 0; w0 < chunks && !stop(); w0 += kWave) {
            const size_t w1 = std::min(chunks, w0 + kWave);
            forRange(w1 - w0, threaded, 1, [&](size_t b, size_t e) {
                // Neighbouring frontier anchors share most neighbours: a chunk keeps each once
                // (stamped with the chunk's number in this thread's array).
                std::vector<uint64_t>& stamp = stamps.local();
                if (stamp.empty()) stamp.assign(lat.anchorCount(), 0);
                for (size_t k = w0 + b; k < w0 + e; ++k) {
                    const uint64_t mark = (stampBase << 32) | (k + 1);
                    for (size_t i = k * kChunk; i < std::min(frontier.size(), (k + 1) * kChunk); ++i)
                        forEachCoupled(lat, frontier[i], false, [&](uint32_t c) {
                            if (stamp[c] == mark || !candidate(c)) return;
                            stamp[c] = mark;
                            found[k].push_back(c);
                        });
                }
            });
            for (size_t k = w0; k < w1; ++k) {
                for (uint32_t c : found[k])
                    if (take(c)) next.push_back(c);
                std::vector<uint32_t>().swap(found[k]);
            }
        }
        frontier.swap(next);
    }
}

/// Sparsity pattern of the lower triangle (diagonal included, the last entry of each row) of
/// the normal matrix: anchors a, b are coupled when an element holds both. Only the lower
/// triangle is ever stored: the matrix is symmetric, and products read it once
/// (multiplySymmetric). With @a free, only the free anchors are unknowns: rows and columns are
/// their positions in @a free (@a loc maps an anchor to its position, or -1 for a fixed one).
void buildPattern(const TLattice& lat, bool threaded, LowerMatrix& A, const std::vector<uint32_t>* free,
                  const std::vector<int32_t>& loc, bool floatValues)
{
    const size_t n = free ? free->size() : lat.anchorCount();
    // Columns from forEachCoupled, one pass: fixed chunks of rows (by row count, so the result
    // does not depend on the threads) fill their own trimmed arrays, which are then copied
    // into place and freed one by one. No per-row vectors, whose allocations and doubling
    // capacities held up to twice the pattern (2.7 GB at d=256), and no counting pass (a
    // second walk over the candidates); the peak, pieces plus the whole, is that of the
    // finished matrix, whose values are allocated after the pieces are gone.
    auto forEachColumn = [&](size_t i, auto&& f) {
        forEachCoupled(lat, free ? (*free)[i] : i, true, [&](uint32_t b) {
            // Free positions keep the anchor order: the lower triangle's columns are b <= a.
            const int32_t c = free ? loc[b] : int32_t(b);
            if (c >= 0) f(c);
        });
    };
    constexpr size_t kRows = 2048;
    const size_t nChunks = (n + kRows - 1) / kRows;
    std::vector<std::vector<int32_t>> pieces(nChunks);
    A.n = int32_t(n);
    A.outer.assign(n + 1, 0);
    forRange(nChunks, threaded, 1, [&](size_t b, size_t e) {
        std::vector<int32_t> buf;
        for (size_t q = b; q < e; ++q) {
            buf.clear();
            for (size_t i = q * kRows; i < std::min(n, (q + 1) * kRows); ++i) {
                const size_t r0 = buf.size();
                forEachColumn(i, [&buf](int32_t c) { buf.push_back(c); });
                std::sort(buf.begin() + ptrdiff_t(r0), buf.end());
                if (buf.size() == r0 || size_t(buf.back()) != i) // every anchor's support holds an element
                    throw ValueError("internal error: normal matrix row " + std::to_string(i) + " without its diagonal");
                A.outer[i + 1] = int32_t(std::min<size_t>(buf.size() - r0, INT32_MAX)); // the row's length for now
            }
            pieces[q].assign(buf.begin(), buf.end()); // trimmed
        }
    });
    int64_t nnz = 0;
    for (size_t i = 0; i < n; ++i) {
        nnz += A.outer[i + 1];
        if (nnz >= INT32_MAX) throw ValueError("normal matrix too large: more than " + std::to_string(INT32_MAX) + " non-zeros");
        A.outer[i + 1] = int32_t(nnz);
    }
    A.inner.resize(size_t(nnz));
    for (size_t q = 0; q < nChunks; ++q) {
        std::copy(pieces[q].begin(), pieces[q].end(), A.inner.begin() + A.outer[q * kRows]);
        std::vector<int32_t>().swap(pieces[q]);
    }
    returnFreedMemory(); // the pieces (a few MB each) mostly came from the heap, not from mmap
    A.single = floatValues;
    if (floatValues) A.floatValues.assign(size_t(nnz), 0.0f); // after the rows are freed
    else A.values.assign(size_t(nnz), 0.0);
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

    /// Start a group over @a sortedUnion (taken; the caller gets the previous union back).
    void reset(std::vector<uint32_t>& sortedUnion, Eigen::Index ch)
    {
        anchors.swap(sortedUnion);
        const Eigen::Index m = Eigen::Index(anchors.size());
        G.setZero(m, m);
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
        const Eigen::MatrixXd& E = *es.Gp; // upper triangle
        for (int i = 0; i < nA; ++i) {
            double* gi = G.col(at[size_t(i)]).data();
            const double* ei = E.col(i).data();
            for (int j = 0; j <= i; ++j) gi[at[size_t(j)]] += ei[j];
        }
        for (int i = 0; i < nA; ++i) b.row(at[size_t(i)]) += es.b.row(i);
    }
};

/// Add a group's system to the lower triangle of A and to B.
/// With a local solve (@a loc non-null), rows and columns are positions of free anchors and a
/// fixed anchor's coupling moves to the right-hand side with its value from @a fixedValues.
template <typename T>
void scatterT(const GroupSystem& gs, LowerMatrix& A, T* values, Eigen::MatrixXd& B, const int32_t* loc,
              const std::vector<double>* fixedValues)
{
    const int nA = int(gs.anchors.size());
    const Eigen::MatrixXd& G = gs.G;
    const Eigen::Index ch = gs.b.cols();
    for (int i = 0; i < nA; ++i) {
        const int64_t r = loc ? loc[gs.anchors[size_t(i)]] : int64_t(gs.anchors[size_t(i)]);
        if (r < 0) continue;
        const int32_t* cols = A.inner.data() + A.outer[size_t(r)];
        T* vals = values + A.outer[size_t(r)];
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
            vals[c - cols] = T(vals[c - cols] + g);
        }
        for (Eigen::Index k = 0; k < ch; ++k) B(r, k) += gs.b(i, k);
    }
}

void scatter(const GroupSystem& gs, LowerMatrix& A, Eigen::MatrixXd& B, const int32_t* loc,
             const std::vector<double>* fixedValues)
{
    if (A.single) scatterT(gs, A, A.floatValues.data(), B, loc, fixedValues);
    else scatterT(gs, A, A.values.data(), B, loc, fixedValues);
}

/// Incomplete Cholesky of a pruned copy of the matrix: couplings weaker than
/// tau * sqrt(a_ii a_jj) are dropped before factorising, which cuts the (serial) factorisation
/// cost while CG still runs on the unpruned matrix.
class PrunedIncompleteCholesky {
public:
    PrunedIncompleteCholesky() = default;
    void setDropTolerance(double tau) { mTau = tau; }
    /// Factorise the pruned lower triangle of @a A (its kept entries copied column by column,
    /// a counting transpose, in double) in place (incompleteCholesky: Eigen's algorithm without
    /// its copies; a restart copies the pruned entries from @a A again). Should it break down
    /// even with shifts, Jacobi instead: L = I, S = diag(A)^-1/2. With mixed precision
    /// (A.single), the factor's values are then kept as float, converted in place, for the
    /// triangular sweeps, which are serial and bound by reading the factor.
    void factorise(const LowerMatrix& A)
    {
        if (A.single) factoriseT(A, A.floatValues.data());
        else factoriseT(A, A.values.data());
    }
    /// The factor L (lower, column-major, diagonal first in each column) and the scaling S of
    /// M = S^-1 L L^T S^-1; the ordering is natural (no permutation).
    /// The factor as compressed columns: size, column starts, row indices and values (double,
    /// or with mixed precision float; the other is null).
    int32_t size() const { return int32_t(mScale.size()); }
    const int32_t* outer() const { return mOuter.data(); }
    const int32_t* inner() const { return mInner.data(); }
    const double* values() const { return mSingle ? nullptr : static_cast<const double*>(mValues.get()); }
    const float* singleValues() const { return mSingle ? static_cast<const float*>(mValues.get()) : nullptr; }
    const Eigen::VectorXd& scaling() const { return mScale; }

private:
    template <typename V> void factoriseT(const LowerMatrix& A, const V* val)
    {
        const int32_t n = A.rows();
        const int32_t* outer = A.outer.data();
        const int32_t* inner = A.inner.data();
        Eigen::VectorXd& d = mRootDiagonal;
        d.resize(n);
        for (int32_t r = 0; r < n; ++r) d[r] = std::sqrt(std::abs(val[outer[r + 1] - 1]));
        const double t = mTau;
        auto keep = [&](int32_t r, int32_t k) {
            const int32_t c = inner[k];
            return c == r || std::abs(val[k]) >= t * d[r] * d[c];
        };
        // Column c of L holds the kept (r, c), r >= c: counted, then filled going down the
        // rows, so each column's rows ascend and its diagonal comes first.
        mOuter.assign(size_t(n) + 1, 0);
        int32_t* start = mOuter.data();
        for (int32_t r = 0; r < n; ++r)
            for (int32_t k = outer[r]; k < outer[r + 1]; ++k)
                if (keep(r, k)) ++start[inner[k] + 1];
        for (int32_t c = 0; c < n; ++c) start[c + 1] += start[c];
        const size_t nnz = size_t(start[n]);
        mInner.assign(nnz, 0);
        mValues.reset(static_cast<double*>(std::malloc(std::max<size_t>(nnz, 1) * sizeof(double))));
        if (!mValues) throw std::bad_alloc();
        double* lv = static_cast<double*>(mValues.get());
        mSingle = false;
        // Columns 0..m-1 of the pruned copy: each row's entries in columns below m (a prefix).
        std::vector<int32_t> next;
        auto fill = [&](int32_t m) {
            next.assign(start, start + m);
            for (int32_t r = 0; r < n; ++r)
                for (int32_t k = outer[r]; k < outer[r + 1] && inner[k] < m; ++k)
                    if (keep(r, k)) {
                        const int32_t o = next[size_t(inner[k])]++;
                        mInner[size_t(o)] = r;
                        lv[o] = double(val[k]);
                    }
            std::vector<int32_t>().swap(next);
        };
        fill(n);
        if (incompleteCholesky(n, mOuter.data(), mInner.data(), lv, mScale, 1e-3, fill)) {
            if (A.single) {
                // In place: float k takes bytes [4k, 4k + 4), which only held doubles before k,
                // already read. The block then shrinks to half (a large block: remapped, not copied).
                for (size_t k = 0; k < nnz; ++k) {
                    const float f = float(lv[k]);
                    std::memcpy(reinterpret_cast<char*>(lv) + 4 * k, &f, sizeof(f));
                }
                void* shrunk = std::realloc(mValues.get(), std::max<size_t>(nnz, 1) * sizeof(float));
                if (shrunk) {
                    mValues.release();
                    mValues.reset(shrunk);
                }
                mSingle = true;
            }
            return;
        }
        mOuter.resize(size_t(n) + 1);
        mInner.resize(size_t(n));
        mValues.reset(static_cast<double*>(std::malloc(std::max<int32_t>(n, 1) * sizeof(double))));
        if (!mValues) throw std::bad_alloc();
        lv = static_cast<double*>(mValues.get());
        for (int32_t j = 0; j < n; ++j) {
            mOuter[size_t(j)] = j;
            mInner[size_t(j)] = j;
            lv[j] = 1.0;
            mScale[j] = mRootDiagonal[j] > 0.0 ? 1.0 / mRootDiagonal[j] : 1.0;
        }
        mOuter[size_t(n)] = n;
    }
    struct Free {
        void operator()(void* p) const { std::free(p); }
    };
    std::vector<int32_t> mOuter, mInner;
    std::unique_ptr<void, Free> mValues; ///< double, or float when mSingle
    bool mSingle = false;
    Eigen::VectorXd mScale, mRootDiagonal;
    double mTau = 0.0;
};

/// The normal matrix as CG reads it: its lower triangle, row-major, values in double or
/// (mixed precision) float. Products accumulate in double either way.
struct RowOperator {
    size_t n = 0;
    const int32_t* outer = nullptr;
    const int32_t* inner = nullptr;
    const double* vd = nullptr; ///< double values, or null
    const float* vf = nullptr;  ///< float values when vd is null
    /// Row blocks for the symmetric product: the rows of block s couple only to columns in
    /// blocks s - 1 and s (first column >= the start of block s - 1), so the even blocks can
    /// write their products and mirrored products at once, then the odd ones. Made from the
    /// pattern alone (independent of the thread count).
    std::vector<size_t> blocks;

    explicit RowOperator(const LowerMatrix& A)
        : n(size_t(A.rows())), outer(A.outer.data()), inner(A.inner.data()), vd(A.values.data())
    {
        // g[x] = the smallest first column of rows >= x; block s + 1 starts at the first row
        // x >= b_s + kMinRows from which on every row's columns are >= b_s.
        constexpr size_t kMinRows = 1024;
        std::vector<int32_t> g(n + 1, std::numeric_limits<int32_t>::max());
        for (size_t r = n; r-- > 0;) g[r] = std::min(g[r + 1], inner[outer[r]]); // rows are never empty
        blocks.push_back(0);
        while (blocks.back() < n) {
            size_t x = std::min(n, blocks.back() + kMinRows);
            while (x < n && size_t(g[x]) < blocks.back()) ++x;
            blocks.push_back(x);
        }
    }
    /// The operator of a matrix assembled in float: CG then reads 8 instead of 12 bytes per
    /// non-zero (value and column).
    static RowOperator ofFloat(const LowerMatrix& A)
    {
        RowOperator op(A);
        op.vd = nullptr;
        op.vf = A.floatValues.data();
        return op;
    }
};

/// Y = A X for several columns at once, reading the stored lower triangle once: row r adds
/// a_rc x_c to y_r and mirrors a_rc x_r into y_c (c < r). The even row blocks run in
/// parallel, then the odd ones (RowOperator::blocks: no two blocks of a pass write the same
/// y), each block's rows in order, so every y sums its terms in a fixed order: the result
/// does not depend on the thread count. The columns are interleaved (one cache line of X and Y
/// per non-zero). @a scratch: the caller's, for the interleaved X and Y.
void multiplySymmetric(const RowOperator& A, const Eigen::MatrixXd& X, Eigen::MatrixXd& Y,
                       std::vector<double>& scratch, bool threaded)
{
    const int ch = int(X.cols());
    const size_t n = A.n, w = size_t(ch);
    // Three channels with AVX: a stride of four (lane 3 zero) for the vector kernel.
    const bool avx = w == 3 && kernels::haveAvx();
    const size_t stride = avx ? 4 : w;
    Y.resize(X.rows(), X.cols());
    scratch.resize(2 * n * stride);
    double* xi = scratch.data();
    double* yi = scratch.data() + n * stride;
    forRange(n, threaded, 8192, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r)
            for (size_t j = 0; j < stride; ++j) {
                xi[r * stride + j] = j < w ? X(Eigen::Index(r), Eigen::Index(j)) : 0.0;
                yi[r * stride + j] = 0.0;
            }
    });
    const size_t nb = A.blocks.size() - 1;
    // The channel count is a compile-time constant in the row loop: the sums stay in
    // registers and the channel loops unroll (same operations in the same order).
    auto pass = [&](auto* val, size_t parity, auto width) {
        constexpr size_t W = decltype(width)::value;
        forRange((nb + 1 - parity) / 2, threaded, 1, [&](size_t b, size_t e) {
            for (size_t q = b; q < e; ++q) {
                const size_t blk = 2 * q + parity;
                if (avx) { // the same operations, four lanes at once
                    kernels::symmetricRows4(A.outer, A.inner, val, A.blocks[blk], A.blocks[blk + 1], xi, yi);
                    continue;
                }
                for (size_t r = A.blocks[blk]; r < A.blocks[blk + 1]; ++r) {
                    double acc[W], xr[W];
                    for (size_t j = 0; j < W; ++j) {
                        acc[j] = 0.0;
                        xr[j] = xi[r * W + j];
                    }
                    const int32_t last = A.outer[r + 1] - 1; // the diagonal
                    for (int32_t k = A.outer[r]; k < last; ++k) {
                        const double v = double(val[k]);
                        const size_t c = size_t(A.inner[k]);
                        const double* xc = xi + c * W;
                        double* yc = yi + c * W;
                        for (size_t j = 0; j < W; ++j) {
                            acc[j] += v * xc[j];
                            yc[j] += v * xr[j];
                        }
                    }
                    const double v = double(val[last]);
                    for (size_t j = 0; j < W; ++j) acc[j] += v * xr[j];
                    for (size_t j = 0; j < W; ++j) yi[r * W + j] += acc[j];
                }
            }
        });
    };
    auto passes = [&](auto width) {
        for (size_t parity = 0; parity < 2; ++parity) {
            if (A.vd) pass(A.vd, parity, width);
            else pass(A.vf, parity, width);
        }
    };
    switch (w) {
    case 1: passes(std::integral_constant<size_t, 1>()); break;
    case 2: passes(std::integral_constant<size_t, 2>()); break;
    case 3: passes(std::integral_constant<size_t, 3>()); break;
    default: throw ValueError("internal error: " + std::to_string(w) + " channels in a product");
    }
    forRange(n, threaded, 8192, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r)
            for (size_t j = 0; j < w; ++j) Y(Eigen::Index(r), Eigen::Index(j)) = yi[r * stride + j];
    });
}

/// Z(:, c) = M^-1 R(:, c) for the columns listed, with the incomplete-Cholesky factor
/// M = S^-1 L L^T S^-1 (Eigen's factor and scaling), reading L once for all columns instead
/// of once per column. Same operations per column as Eigen's own solve. @a t: scratch.
void applyPreconditioner(const PrunedIncompleteCholesky& M, const Eigen::MatrixXd& R, Eigen::MatrixXd& Z,
                         const std::vector<int>& cols, std::vector<double>& t)
{
    const Eigen::VectorXd& S = M.scaling();
    const int32_t n = M.size();
    const int m = int(cols.size());
    if (m == 0) return;
    const int32_t* outer = M.outer();
    const int32_t* inner = M.inner();
    const double* val = M.values();
    const float* valf = M.singleValues();
    // Three columns with AVX: a stride of four (lane 3 zero) for the vector kernel.
    const bool avx = m == 3 && kernels::haveAvx();
    const size_t stride = avx ? 4 : size_t(m);
    t.resize(size_t(n) * stride);
    for (int32_t i = 0; i < n; ++i)
        for (size_t q = 0; q < stride; ++q)
            t[size_t(i) * stride + q] = q < size_t(m) ? S[i] * R(i, cols[q]) : 0.0;
    // The two triangular sweeps, with the column count a compile-time constant (the sums stay
    // in registers; same operations in the same order), reading the factor in double or, with
    // mixed precision, float (sums in double either way).
    auto sweepsT = [&](auto count, const auto* val) {
        constexpr int M = decltype(count)::value;
        // L y = x, column by column of L (the diagonal entry comes first in each column).
        for (int32_t j = 0; j < n; ++j) {
            double* tj = t.data() + size_t(j) * size_t(M);
            const double d = val[outer[j]];
            double y[M];
            for (int q = 0; q < M; ++q) y[q] = tj[q] = tj[q] / d;
            for (int32_t k = outer[j] + 1; k < outer[j + 1]; ++k) {
                double* ti = t.data() + size_t(inner[k]) * size_t(M);
                const double l = val[k];
                for (int q = 0; q < M; ++q) ti[q] -= y[q] * l;
            }
        }
        // L^T z = y, row by row of L^T (= column of L), last first.
        for (int32_t j = n - 1; j >= 0; --j) {
            double acc[M];
            double* tj = t.data() + size_t(j) * size_t(M);
            for (int q = 0; q < M; ++q) acc[q] = tj[q];
            for (int32_t k = outer[j] + 1; k < outer[j + 1]; ++k) {
                const double* ti = t.data() + size_t(inner[k]) * size_t(M);
                const double l = val[k];
                for (int q = 0; q < M; ++q) acc[q] -= l * ti[q];
            }
            const double d = val[outer[j]];
            for (int q = 0; q < M; ++q) tj[q] = acc[q] / d;
        }
    };
    auto sweeps = [&](auto count) {
        if (avx && valf) kernels::triangularSweeps4(n, outer, inner, valf, t.data());
        else if (avx) kernels::triangularSweeps4(n, outer, inner, val, t.data());
        else if (valf) sweepsT(count, valf);
        else sweepsT(count, val);
    };
    switch (m) {
    case 1: sweeps(std::integral_constant<int, 1>()); break;
    case 2: sweeps(std::integral_constant<int, 2>()); break;
    case 3: sweeps(std::integral_constant<int, 3>()); break;
    default: throw ValueError("internal error: " + std::to_string(m) + " columns in a preconditioner solve");
    }
    for (int32_t i = 0; i < n; ++i)
        for (int q = 0; q < m; ++q) Z(i, cols[size_t(q)]) = S[i] * t[size_t(i) * stride + size_t(q)];
}

/// Preconditioned conjugate gradients for the columns of B together: every column runs its own
/// recurrence (the same iterates as a solve per column), but each iteration reads the matrix
/// and the preconditioner once for all of them, and the product runs on all threads. A column
/// stops when the largest entry of its preconditioned residual M^-1 r, an estimate of the
/// largest control-value correction still to come, is at most @a stepTol. Unlike
/// ||r|| / ||b||, this does not loosen with the size of the lattice, so a warm start after a
/// local refinement still resolves the change. Returns the largest iteration count.
int solveMultiCG(const RowOperator& A, const PrunedIncompleteCholesky& M, const Eigen::MatrixXd& B, Eigen::MatrixXd& X,
                 double stepTol, int maxIter, bool threaded)
{
    const int ch = int(B.cols());
    Eigen::MatrixXd R, Z, P, Q;
    std::vector<double> scratch; // interleaved columns, reused by every product and solve
    multiplySymmetric(A, X, Q, scratch, threaded);
    R = B - Q;
    std::vector<double> rz(B.cols());
    std::vector<bool> active(B.cols(), true);
    Z.resize(R.rows(), ch);
    std::vector<int> cols;
    for (int c = 0; c < ch; ++c) cols.push_back(c);
    applyPreconditioner(M, R, Z, cols, scratch);
    for (int c = 0; c < ch; ++c) {
        rz[size_t(c)] = R.col(c).dot(Z.col(c));
        if (!(Z.col(c).lpNorm<Eigen::Infinity>() > stepTol)) active[size_t(c)] = false;
    }
    P = Z;
    int iters = 0;
    while (iters < maxIter && std::find(active.begin(), active.end(), true) != active.end()) {
        multiplySymmetric(A, P, Q, scratch, threaded);
        ++iters;
        cols.clear();
        for (int c = 0; c < ch; ++c) {
            if (!active[size_t(c)]) continue;
            const double alpha = rz[size_t(c)] / P.col(c).dot(Q.col(c));
            X.col(c) += alpha * P.col(c);
            R.col(c) -= alpha * Q.col(c);
            cols.push_back(c);
        }
        applyPreconditioner(M, R, Z, cols, scratch);
        for (int c : cols) {
            if (!(Z.col(c).lpNorm<Eigen::Infinity>() > stepTol)) {
                active[size_t(c)] = false;
                continue;
            }
            const double rzNew = R.col(c).dot(Z.col(c));
            P.col(c) = Z.col(c) + (rzNew / rz[size_t(c)]) * P.col(c);
            rz[size_t(c)] = rzNew;
        }
    }
    return iters;
}

} // namespace

double SampleStats::range() const
{
    double r = 0.0;
    for (int c = 0; c < 3; ++c) r = std::max(r, vmax[c] - vmin[c]);
    return r > 0.0 ? r : 1.0;
}

SampleStats sampleStats(const SampleSource& src)
{
    SampleStats s;
    const int ch = src.channels();
    for (int c = 0; c < 3; ++c) {
        s.vmin[c] = c < ch ? 1e300 : 0.0;
        s.vmax[c] = c < ch ? -1e300 : 0.0;
    }
    auto cur = src.cursor();
    double v[3];
    for (const auto& box : src.regions())
        for (auto it = box.beginZYX(); it; ++it) {
            if (!cur->at(*it, v)) continue;
            bool finite = true;
            for (int c = 0; c < ch; ++c) finite = finite && std::isfinite(v[c]);
            if (!finite) {
                if (s.nonFinite++ == 0) s.firstNonFinite = *it;
                continue;
            }
            ++s.count;
            for (int c = 0; c < ch; ++c) {
                s.vmin[c] = std::min(s.vmin[c], v[c]);
                s.vmax[c] = std::max(s.vmax[c], v[c]);
            }
        }
    if (s.count == 0)
        for (int c = 0; c < 3; ++c) s.vmin[c] = s.vmax[c] = 0.0;
    return s;
}

namespace {
/// Error of the model at sample @a i: the largest |model - data| over its @a ch channels;
/// adds the channels' squared differences to @a sq where given.
inline double sampleError(const std::vector<double>& val, const std::vector<double>& q, size_t i, int ch,
                          double* sq = nullptr)
{
    double em = 0.0;
    for (int c = 0; c < ch; ++c) {
        const double d = val[i * size_t(ch) + size_t(c)] - q[i * size_t(ch) + size_t(c)];
        em = std::max(em, std::abs(d));
        if (sq) *sq += d * d;
    }
    return em;
}

/// The samples of one cell (integer positions lo..hi-1, plus hi on the domain's upper faces)
/// and the model's values there, through a Streamer; the arrays are kept from cell to cell.
struct CellSamples {
    std::vector<openvdb::Vec3d> pts;
    std::vector<double> q, val; ///< data and model values, pts.size() x channels
    std::vector<uint8_t> inside;
    std::vector<int32_t> pos[3];
    void gather(const IntBox& cb, const IntBox& dom, SampleSource::Cursor& cur,
                model::BezierField::Streamer& stream, int ch)
    {
        for (int a = 0; a < 3; ++a) axisPositions(cb.lo[a], cb.hi[a], dom.hi[a], pos[a]);
        pts.clear();
        q.clear();
        double v[3];
        for (int32_t z : pos[2])
            for (int32_t y : pos[1])
                for (int32_t x : pos[0])
                    if (cur.at(Coord(x, y, z), v)) {
                        pts.emplace_back(x, y, z);
                        q.insert(q.end(), v, v + ch);
                    }
        val.resize(pts.size() * size_t(ch));
        inside.resize(pts.size());
        stream.values(pts.data(), pts.size(), val.data(), inside.data());
    }
};
} // namespace

ErrorStats measureError(const model::Attribute& attr, const SampleSource& src, double range, bool threaded,
                        const std::vector<int32_t>* sameAs, const ErrorStats* previous)
{
    const TLattice& lat = attr.lattice();
    const IntBox dom = lat.domain();
    const int ch = attr.channels();
    const size_t ncell = lat.cellCount();
    if (sameAs && (sameAs->size() != ncell || !previous))
        throw ValueError("measureError: the cell correspondence does not match the lattice");
    ErrorStats out;
    out.cellMaxError.assign(ncell, 0.0f);
    out.cellSum.assign(ncell, 0.0);
    out.cellSq.assign(ncell, 0.0);
    out.cellCount.assign(ncell, 0);
    std::vector<double>& cellSum = out.cellSum;
    std::vector<double>& cellSq = out.cellSq;
    std::vector<uint64_t>& cellCount = out.cellCount;
    // Root by root (a root's cells are consecutive and share its cell lists), each cell's
    // samples through a Streamer: the model's elements are extracted, evaluated and
    // forgotten (kept, they would take gigabytes at millions of control points).
    forRange(size_t(lat.rootCount()), threaded, 1, [&](size_t b, size_t e) {
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field());
        CellSamples cs;
        for (size_t root = b; root < e; ++root)
            for (size_t c = lat.rootCells(root).first; c < lat.rootCells(root).second; ++c) {
                if (sameAs && (*sameAs)[c] >= 0) {
                    const size_t o = size_t((*sameAs)[c]);
                    out.cellMaxError[c] = previous->cellMaxError[o];
                    cellSum[c] = previous->cellSum[o];
                    cellSq[c] = previous->cellSq[o];
                    cellCount[c] = previous->cellCount[o];
                    continue;
                }
                cs.gather(lat.cellBox(c), dom, *cur, stream, ch);
                const std::vector<openvdb::Vec3d>& pts = cs.pts;
                const std::vector<double>&q = cs.q, &val = cs.val;
                float mx = 0.0f;
                double sum = 0.0, sq = 0.0;
                for (size_t i = 0; i < pts.size(); ++i) {
                    const double em = sampleError(val, q, i, ch, &sq);
                    sum += em;
                    mx = std::max(mx, float(em / range));
                }
                out.cellMaxError[c] = mx;
                cellSum[c] = sum;
                cellSq[c] = sq;
                cellCount[c] = pts.size();
            }
    });
    double sum = 0.0, sq = 0.0, mx = 0.0;
    for (size_t c = 0; c < ncell; ++c) {
        sum += cellSum[c];
        sq += cellSq[c];
        out.samples += cellCount[c];
        mx = std::max(mx, double(out.cellMaxError[c]));
    }
    out.maxError = mx;
    if (out.samples) {
        out.meanError = sum / double(out.samples) / range;
        out.rmse = std::sqrt(sq / double(out.samples * uint64_t(ch)));
    }
    return out;
}

bool errorWithin(const model::Attribute& attr, const SampleSource& src, double range, double tolerance,
                 const std::vector<uint32_t>& cells, bool threaded, size_t* visited)
{
    const TLattice& lat = attr.lattice();
    const IntBox dom = lat.domain();
    const int ch = attr.channels();
    const double bound = tolerance * range;
    std::atomic<bool> above{false};
    std::atomic<size_t> count{0};
    // The first cells alone (usually those with the largest errors), then the rest in ranges.
    auto visit = [&](size_t b, size_t e) {
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field());
        CellSamples cs;
        for (size_t i = b; i < e && !above.load(std::memory_order_relaxed); ++i) {
            const uint32_t c = cells[i];
            if (c >= lat.cellCount()) throw ValueError("errorWithin: a cell index beyond the lattice");
            cs.gather(lat.cellBox(c), dom, *cur, stream, ch);
            count.fetch_add(1, std::memory_order_relaxed);
            for (size_t k = 0; k < cs.pts.size(); ++k)
                if (!(sampleError(cs.val, cs.q, k, ch) <= bound)) {
                    above = true;
                    break;
                }
        }
    };
    const size_t head = std::min<size_t>(cells.size(), 256);
    visit(0, head);
    if (!above && head < cells.size())
        forRange(cells.size() - head, threaded, 64, [&](size_t b, size_t e) { visit(head + b, head + e); });
    if (visited) *visited = count;
    return !above;
}

namespace {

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
    buildPattern(lat, opts.threaded, A, free, loc, mixed);
    const auto tAssemble = Clock::now();
    Eigen::MatrixXd B = Eigen::MatrixXd::Zero(int64_t(n), ch);

    // The elements to assemble, by spatial block of one root cell: all, or those in the
    // support of a free anchor. A basis function's support is at most four root cells wide,
    // so blocks of one colour (block coordinates equal modulo 5) share no anchor and are
    // assembled in parallel; every matrix entry still sums its contributions in a fixed order
    // (colours in turn, a block's elements in order). The elements come from the cells' cuts
    // (the lattice needs no element anchor lists, which at d=256 hold 1 GB): cells in order,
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
    const size_t nroot = size_t(lat.rootCount());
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
    // Blocks that may hold an element to assemble: all, or (local solve) those a free anchor's
    // support meets.
    std::vector<uint8_t> wanted(nroot, free ? 0 : 1);
    if (free)
        for (uint32_t a : *free) lat.forEachRootMeeting(lat.support(a), [&](size_t r) { wanted[r] = 1; });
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
    tbb::enumerable_thread_specific<ElementCache> caches;
    tbb::enumerable_thread_specific<ElementScratch> scratches;
    for (int colour = 0; colour < kColours; ++colour) {
        const auto& list = byColour[colour];
        forRange(list.size(), opts.threaded, 1, [&](size_t b, size_t e) {
            auto cur = src.cursor();
            ElementSystem es;
            GroupSystem gs;
            std::vector<uint32_t> un, tmp;
            Eigen::MatrixXd phi, q;
            ElementCache& cache = caches.local();
            ElementScratch& scratch0 = scratches.local();
            std::vector<uint32_t> scratch[8];
            std::pair<const uint32_t*, const uint32_t*> anchorsOf[8];
            std::vector<ElementRef> els;
            CellLists lists;
            std::array<std::vector<int32_t>, 3> cuts;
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
                                      sigma, es, phi, q, &cache, scratch0);
                        gs.add(es);
                    }
                    scatter(gs, A, B, free ? loc.data() : nullptr, guess);
                }
            }
        });
    }
    // A tiny ridge keeps anchors without samples or curvature (sigma = 0) well posed.
    // (In float it only survives where the diagonal is zero, which is where it is needed.)
    auto addRidge = [&](auto* vals) {
        using T = std::remove_pointer_t<decltype(vals)>;
        double diag = 0.0; // the diagonal is the last entry of each row
        for (size_t r = 0; r < n; ++r) diag += double(vals[size_t(A.outer[r + 1] - 1)]);
        const double ridge = 1e-12 * std::max(diag / double(std::max<size_t>(n, 1)), 1e-300);
        for (size_t r = 0; r < n; ++r) {
            T& d = vals[size_t(A.outer[r + 1] - 1)];
            d = T(d + ridge);
        }
    };
    if (A.single) addRidge(A.floatValues.data());
    else addRidge(A.values.data());

    PrunedIncompleteCholesky ic;
    ic.setDropTolerance(opts.preconditionerDropTolerance);
    const auto tFactor = Clock::now();
    std::optional<RowOperator> op;
    op.emplace(A.single ? RowOperator::ofFloat(A) : RowOperator(A));
    ic.factorise(A);
    returnFreedMemory(); // the factorisation's update lists and column scratch
    Eigen::MatrixXd X = Eigen::MatrixXd::Zero(int64_t(n), ch);
    if (hasGuess)
        for (size_t i = 0; i < n; ++i) {
            const size_t a = free ? (*free)[i] : i;
            for (int c = 0; c < ch; ++c) X(int64_t(i), c) = (*guess)[a * size_t(ch) + size_t(c)];
        }
    const auto tSolve = Clock::now();
    const double stepTol = opts.solverTolerance * opts.tolerance * valueRange;
    const int iters = solveMultiCG(*op, ic, B, X, stepTol, opts.solverMaxIterations, opts.threaded);
    if (cgIterations) *cgIterations = iters;
    if (opts.log) {
        Eigen::MatrixXd AX;
        std::vector<double> scratch;
        multiplySymmetric(*op, X, AX, scratch, opts.threaded);
        char line[256];
        std::snprintf(line, sizeof(line),
                      "%s: %zu unknowns, %ld non-zeros; pattern %.2f s, assembly %.2f s, "
                      "preconditioner %.2f s (%ld entries), %d CG iterations %.2f s (%s matrix, %zu product blocks), "
                      "relative residual %.2g",
                      free ? "local solve" : "solve", n, long(A.nonZeros()),
                      std::chrono::duration<double>(tAssemble - tPattern).count(),
                      std::chrono::duration<double>(tFactor - tAssemble).count(),
                      std::chrono::duration<double>(tSolve - tFactor).count(), long(ic.outer()[ic.size()]), iters,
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

/// A solve over more unknowns than FitOptions::solveBlockSize, as one sweep of block solves
/// (multiplicative Schwarz): the unknowns (all anchors, or @a free) in Morton order of their
/// root cell, cut into ceil(n / solveBlockSize) runs of equal size; each run is solved with
/// max(1, localRings) rings of coupled neighbours among the unknowns around it, everything
/// else held at its latest value. Later blocks start from the earlier blocks' values, so an
/// overlap is solved again with both sides fitted. Memory is that of one block's system.
std::vector<double> solveInBlocks(const TLattice& lat, const SampleSource& src, double sigma,
                                  const std::vector<double>& guess, const FitOptions& opts, double valueRange,
                                  const std::vector<uint32_t>* free)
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
        growRings(
            lat, blockFree, std::max(1, opts.localRings), opts.threaded,
            [&](uint32_t b) { return isUnknown[b] && !inBlock[b]; },
            [&](uint32_t b) {
                if (!isUnknown[b] || inBlock[b]) return false;
                inBlock[b] = 1;
                blockFree.push_back(b);
                return true;
            },
            [] { return false; });
        std::sort(blockFree.begin(), blockFree.end());
        for (uint32_t a : blockFree) inBlock[a] = 0;
        values = solveSystem(lat, src, sigma, &values, opts, nullptr, valueRange, &blockFree);
    }
    return values;
}

} // namespace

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

size_t refineByLocalFit(TLattice& lat, const SampleSource& src, const std::vector<double>& background,
                        double absTolerance, int minCell, bool threaded)
{
    const int ch = src.channels();
    size_t splits = 0;
    int h = 0;
    for (const auto& nd : lat.nodes())
        if (nd.isLeaf()) h = std::max(h, nd.size);
    for (; h > std::max(minCell, 1); h /= 2) {
        std::vector<int32_t> cand;
        for (size_t i = 0; i < lat.nodes().size(); ++i)
            if (lat.nodes()[i].isLeaf() && lat.nodes()[i].size == h) cand.push_back(int32_t(i));
        if (cand.empty()) continue;
        const WindowOperator op(h, h); // margins below h change little once the octree is graded
        std::vector<uint8_t> split(cand.size(), 0);
        forRange(cand.size(), threaded, 8, [&](size_t b, size_t e) {
            auto cur = src.cursor();
            WindowScratch ws;
            for (size_t i = b; i < e; ++i)
                split[i] = windowResidual(op, lat.nodes()[size_t(cand[i])].origin, *cur, ch, background, ws) >
                           absTolerance;
        });
        for (size_t i = 0; i < cand.size(); ++i)
            if (split[i]) {
                lat.split(cand[i]);
                ++splits;
            }
    }
    return splits;
}

namespace {

/// blockErrors from the per-cell sums of the measurement @a err of @a attr: a cell whose
/// sample positions lie in one block adds its sums to that block; the samples of the others
/// (cells larger than a block, or on the domain's upper faces, which also hold the positions
/// of the next block) are evaluated again, one by one. Saves blockErrors' full pass.
std::vector<float> blockErrorsFromCells(const model::Attribute& attr, const SampleSource& src, double range,
                                        const model::ActiveBlocks& blocks, const ErrorStats& err, bool threaded)
{
    const TLattice& lat = attr.lattice();
    if (err.cellSum.size() != lat.cellCount() || err.cellCount.size() != lat.cellCount())
        return blockErrors(attr, src, range, blocks, threaded);
    const std::vector<Coord> sorted = blocks.sortedBlocks();
    auto indexOf = [&sorted](const Coord& b) -> int64_t {
        const auto it = std::lower_bound(sorted.begin(), sorted.end(), b);
        return it != sorted.end() && *it == b ? int64_t(it - sorted.begin()) : -1;
    };
    const IntBox dom = lat.domain();
    std::vector<double> sum(sorted.size(), 0.0);
    std::vector<uint64_t> count(sorted.size(), 0);
    std::vector<uint32_t> spanning;
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        if (err.cellCount[c] == 0) continue;
        const IntBox cb = lat.cellBox(c);
        Coord last;
        for (int a = 0; a < 3; ++a) last[a] = cb.hi[a] == dom.hi[a] ? cb.hi[a] : cb.hi[a] - 1;
        const Coord b = blocks.blockOf(cb.lo);
        if (b != blocks.blockOf(last)) {
            spanning.push_back(uint32_t(c));
            continue;
        }
        const int64_t i = indexOf(b);
        if (i < 0) return blockErrors(attr, src, range, blocks, threaded); // samples outside the blocks
        sum[size_t(i)] += err.cellSum[c];
        count[size_t(i)] += err.cellCount[c];
    }
    // The spanning cells' samples: errors in parallel (fixed chunks), added in cell order.
    const int ch = attr.channels();
    constexpr size_t kCells = 256;
    const size_t chunks = (spanning.size() + kCells - 1) / kCells;
    std::vector<std::vector<std::pair<int64_t, double>>> found(chunks); // (block, error) per sample
    forRange(chunks, threaded, 1, [&](size_t b, size_t e) {
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field());
        CellSamples cs;
        for (size_t k = b; k < e; ++k)
            for (size_t s = k * kCells; s < std::min(spanning.size(), (k + 1) * kCells); ++s) {
                cs.gather(lat.cellBox(spanning[s]), dom, *cur, stream, ch);
                for (size_t i = 0; i < cs.pts.size(); ++i)
                    found[k].emplace_back(indexOf(blocks.blockOf(Coord::round(cs.pts[i]))), sampleError(cs.val, cs.q, i, ch));
            }
    });
    for (const auto& list : found)
        for (const auto& [i, em] : list) {
            if (i < 0) return blockErrors(attr, src, range, blocks, threaded);
            sum[size_t(i)] += em;
            ++count[size_t(i)];
        }
    const double inv = range > 0.0 ? 1.0 / range : 0.0;
    std::vector<float> out(sorted.size(), 0.0f);
    for (size_t i = 0; i < sorted.size(); ++i)
        if (count[i]) out[i] = float(sum[i] / double(count[i]) * inv);
    return out;
}

} // namespace

model::Attribute fitAttribute(const std::string& name, const SampleSource& src, const std::vector<double>& background,
                              const model::TSplineVolume& domainModel, const FitOptions& userOptions)
{
    const auto t0 = Clock::now();
    if (userOptions.quantise && !(userOptions.fitShare > 0.0 && userOptions.fitShare <= 1.0))
        throw ValueError("fit share must be in (0, 1]");
    // With quantisation the fit aims for its share of the tolerance; the rest goes to the step.
    FitOptions opts = userOptions;
    if (opts.quantise) opts.tolerance *= opts.fitShare;
    const int ch = src.channels();
    const model::AttributeType type = ch == 3 ? model::AttributeType::Vec3 : model::AttributeType::Float;
    if (opts.initialCell < 1 || (opts.initialCell & (opts.initialCell - 1)))
        throw ValueError("initial cell size " + std::to_string(opts.initialCell) + " is not a power of two");
    if (!(opts.tolerance > 0.0)) throw ValueError("tolerance must be positive");
    if (!(opts.smoothing >= 0.0)) throw ValueError("smoothing must be >= 0");

    const SampleStats ss = sampleStats(src);
    if (ss.nonFinite)
        throw ValueError("grid '" + name + "' has " + std::to_string(ss.nonFinite) + " NaN/Inf voxels (first at [" +
                         std::to_string(ss.firstNonFinite[0]) + "," + std::to_string(ss.firstNonFinite[1]) + "," +
                         std::to_string(ss.firstNonFinite[2]) + "])");
    if (ss.count == 0) throw ValueError("grid '" + name + "' has no samples (no active voxels)");
    const double range = ss.range();

    lattice::TLattice lat = domainModel.makeLattice();
    lat.refineUniform(opts.initialCell);
    const auto tLocal = Clock::now();
    if (opts.localRefinement) {
        const size_t firstNew = lat.nodes().size(); // a uniform octree is graded
        const size_t n = refineByLocalFit(lat, src, background, opts.tolerance * range, opts.minCell, opts.threaded);
        if (opts.graded) lat.balance(firstNew);
        if (opts.log) {
            char line[128];
            std::snprintf(line, sizeof(line), "local refinement: %zu cells split in %.2f s", n,
                          std::chrono::duration<double>(Clock::now() - tLocal).count());
            opts.log(line);
        }
    }
    lat.build(false); // no element anchor lists: the solves and the lazy model use the cells'
    // Made with the first solve's values: a constant attribute here would be extracted once for
    // nothing (about 5 s at 1.9M control points).
    std::optional<model::Attribute> current;
    std::vector<double> guess(lat.anchorCount() * size_t(ch));
    {
        // Start from a quasi-interpolant of the data: per axis (-f(t1) + 8 f(t2) - f(t3)) / 6
        // at the anchor's inner knots, which reproduces cubics on uniform knots, so CG mostly
        // has the interfaces left to resolve. Where a knot repeats (domain boundary) or a
        // sample is missing: the nearest sample to the Greville point, or else the background
        // (what the volume holds where it has no samples). Anchors without data are moved
        // only by the weak thin-plate term, so CG corrects their start slowly: starting them
        // at mid-range took fog d=128 38 CG iterations instead of 17 (and blocked solves 2-3
        // times more), for the same errors.
        const double wq[3] = {-1.0 / 6.0, 8.0 / 6.0, -1.0 / 6.0};
        forRange(lat.anchorCount(), opts.threaded, 1024, [&](size_t b, size_t e) {
            auto cur = src.cursor();
            double v[3], acc[3];
            for (size_t a = b; a < e; ++a) {
                const lattice::Anchor& an = lat.anchors()[a];
                bool ok = true;
                for (int ax = 0; ax < 3; ++ax)
                    ok = ok && an.knots[ax][1] < an.knots[ax][2] && an.knots[ax][2] < an.knots[ax][3];
                if (ok) {
                    acc[0] = acc[1] = acc[2] = 0.0;
                    for (int k = 0; k < 3 && ok; ++k)
                        for (int j = 0; j < 3 && ok; ++j)
                            for (int i = 0; i < 3; ++i) {
                                if (!cur->at(Coord(an.knots[0][1 + i], an.knots[1][1 + j], an.knots[2][1 + k]), v)) {
                                    ok = false;
                                    break;
                                }
                                const double w = wq[i] * wq[j] * wq[k];
                                for (int c = 0; c < ch; ++c) acc[c] += w * v[c];
                            }
                }
                if (!ok) {
                    const openvdb::Vec3d g = lat.greville(a);
                    const bool s = cur->at(Coord(int32_t(std::lround(g[0])), int32_t(std::lround(g[1])),
                                                 int32_t(std::lround(g[2]))), v);
                    for (int c = 0; c < ch; ++c) acc[c] = s ? v[c] : background[size_t(c)];
                }
                for (int c = 0; c < ch; ++c) guess[a * size_t(ch) + size_t(c)] = acc[c];
            }
        });
    }

    model::FitStats stats;
    stats.valid = true;
    stats.sampleCount = ss.count;
    stats.valueMin = *std::min_element(ss.vmin, ss.vmin + ch);
    stats.valueMax = *std::max_element(ss.vmax, ss.vmax + ch);
    stats.tolerance = userOptions.tolerance;
    stats.smoothing = opts.smoothing;

    std::unique_ptr<model::Attribute> best;
    ErrorStats bestErr;
    std::vector<uint32_t> freeAnchors; // after a refinement: the anchors a local solve updates
    // After a refinement with a local solve: per cell of the new lattice, the cell of the
    // previous one with the same box and the same functions over it (or -1), so that the
    // measurement takes its statistics from the previous round's (prevErr).
    std::vector<int32_t> sameAs;
    ErrorStats prevErr;
    for (int it = 1; it <= std::max(1, opts.maxIterations); ++it) {
        const auto ti = Clock::now();
        std::vector<double> values =
            solveInBlocks(lat, src, opts.smoothing, guess, opts, range, freeAnchors.empty() ? nullptr : &freeAnchors);
        const auto tExtract = Clock::now();
        // A lazy model, which extracts nothing until evaluated: the error measurement and the
        // next warm start stream its elements (BezierField::Streamer) from the cells' anchor
        // lists, so the lattice needs no element anchors and the model never holds its
        // elements. The lattice moves into the model (the next refinement starts from a copy).
        if (current)
            current->setLattice(std::move(lat), std::move(values), opts.threaded);
        else
            current.emplace(name, type, std::move(lat), background, std::move(values), model::Precision::Float32,
                            opts.threaded, model::Extraction::Lazy);
        model::Attribute& attr = *current;
        const auto tMeasure = Clock::now();
        ErrorStats err =
            measureError(attr, src, range, opts.threaded, sameAs.empty() ? nullptr : &sameAs, &prevErr);
        if (opts.log) {
            const size_t kept = size_t(std::count_if(sameAs.begin(), sameAs.end(), [](int32_t o) { return o >= 0; }));
            char line[160];
            std::snprintf(line, sizeof(line),
                          "model set up in %.2f s, error measurement %.2f s (%zu of %zu cells evaluated)",
                          std::chrono::duration<double>(tMeasure - tExtract).count(),
                          std::chrono::duration<double>(Clock::now() - tMeasure).count(),
                          attr.lattice().cellCount() - kept, attr.lattice().cellCount());
            opts.log(line);
        }
        sameAs.clear();
        model::IterationStats is;
        is.controlPoints = attr.lattice().anchorCount();
        is.maxError = err.maxError;
        is.meanError = err.meanError;
        is.seconds = std::chrono::duration<double>(Clock::now() - ti).count();
        stats.iterations.push_back(is);
        if (opts.progress) opts.progress(it, is);
        if (!best || err.maxError < bestErr.maxError) {
            best = std::make_unique<model::Attribute>(attr);
            bestErr.samples = err.samples; // the totals, and the per-cell sums for the block errors
            bestErr.maxError = err.maxError;
            bestErr.meanError = err.meanError;
            bestErr.rmse = err.rmse;
            bestErr.cellSum = err.cellSum;
            bestErr.cellCount = err.cellCount;
            if (opts.quantise) bestErr.cellMaxError = err.cellMaxError; // where quantisation may fail
        }
        if (err.maxError <= opts.tolerance || it == opts.maxIterations) break;

        // Refine: split every cell whose error exceeds the tolerance. A cell already at the
        // minimum size cannot improve by itself: split instead the coarser cells within four
        // of its widths (a 2-voxel neighbour's basis functions reach 4 voxels).
        std::vector<int32_t> marked;
        const lattice::TLattice& cur = attr.lattice();
        const double threshold = std::max(opts.markThreshold * opts.tolerance, opts.markFraction * err.maxError);
        for (size_t c = 0; c < cur.cellCount(); ++c) {
            if (!(err.cellMaxError[c] > threshold)) continue;
            const IntBox cb = cur.cellBox(c);
            const int32_t w = cb.extent()[0];
            if (w > opts.minCell) {
                marked.push_back(cur.cellNode(c));
                continue;
            }
            const IntBox around{cb.lo - Coord(4 * w), cb.hi + Coord(4 * w)};
            for (int32_t o : cur.cellsOverlapping(around))
                if (cur.cellBox(size_t(o)).extent()[0] > opts.minCell) marked.push_back(cur.cellNode(size_t(o)));
        }
        std::sort(marked.begin(), marked.end());
        marked.erase(std::unique(marked.begin(), marked.end()), marked.end());
        if (marked.empty()) break;
        const auto tRefine = Clock::now();
        lat = cur;
        // Only the new leaves need grading against their neighbours (cur is graded): a full
        // pass checked every leaf, 0.8 s at procedural 128^3 however few cells were split.
        const size_t firstNew = lat.nodes().size();
        for (int32_t nd : marked) lat.split(nd);
        if (opts.graded) lat.balance(firstNew);
        lat.build(false);
        if (opts.log) {
            char line[128];
            std::snprintf(line, sizeof(line), "refinement: %zu cells split, lattice built in %.2f s", marked.size(),
                          std::chrono::duration<double>(Clock::now() - tRefine).count());
            opts.log(line);
        }
        // Warm start: anchors whose basis function did not change keep their solved values;
        // new or changed ones take the current model at their Greville points. The residual
        // then starts non-zero only near the refinement. (Logged with the free set's growth.)
        const auto tWarm = Clock::now();
        const size_t na = lat.anchorCount();
        guess.assign(na * size_t(ch), 0.0);
        const std::vector<double>& solved = attr.controlValues();
        std::vector<uint8_t> isFree(na, 0);
        std::vector<uint8_t> kept(cur.anchorCount(), 0); // old anchors with a same new one
        forRange(na, opts.threaded, 4096, [&](size_t b, size_t e) {
            for (size_t a = b; a < e; ++a) {
                const lattice::Anchor& an = lat.anchors()[a];
                const int64_t o = cur.findAnchor(an.position, an.phantom);
                const bool same = o >= 0 && cur.anchors()[size_t(o)].knots == an.knots;
                if (same) {
                    for (int c = 0; c < ch; ++c)
                        guess[a * size_t(ch) + size_t(c)] = solved[size_t(o) * size_t(ch) + size_t(c)];
                    kept[size_t(o)] = 1; // one new anchor per position: distinct bytes
                }
                isFree[a] = same ? 0 : 1;
            }
        });
        std::vector<uint32_t> frontier;
        for (size_t a = 0; a < na; ++a)
            if (isFree[a]) frontier.push_back(uint32_t(a));
        // The changed anchors start from the current model at their Greville points, streamed
        // (the model keeps no elements) in order of the current lattice's cells, so that each
        // range of them visits its own roots and cells.
        {
            std::vector<std::pair<int32_t, uint32_t>> byCell(frontier.size());
            forRange(frontier.size(), opts.threaded, 16384, [&](size_t b, size_t e) {
                for (size_t i = b; i < e; ++i) byCell[i] = {cur.cellAt(lat.greville(frontier[i])), frontier[i]};
            });
            std::sort(byCell.begin(), byCell.end());
            forRange(byCell.size(), opts.threaded, 16384, [&](size_t b, size_t e) {
                std::vector<openvdb::Vec3d> g(e - b);
                std::vector<double> val((e - b) * size_t(ch), 0.0);
                std::vector<uint8_t> inside(e - b);
                for (size_t i = b; i < e; ++i) g[i - b] = lat.greville(byCell[i].second);
                model::BezierField::Streamer(attr.field()).values(g.data(), g.size(), val.data(), inside.data());
                for (size_t i = b; i < e; ++i)
                    for (int c = 0; c < ch; ++c)
                        guess[size_t(byCell[i].second) * size_t(ch) + size_t(c)] = val[(i - b) * size_t(ch) + size_t(c)];
            });
        }
        const size_t changed = frontier.size();
        // The refit changes the model mostly near the refinement: solve for the new and
        // changed anchors and localRings rings of neighbours (anchors sharing an element)
        // around them, the rest held. Each ring spans about three knot intervals, over which a
        // least-squares spline's response to a local change decays about 50-fold.
        freeAnchors.clear();
        if (opts.localRings > 0) {
            // Most of the anchors free: solve globally. The rings only grow the free set, so
            // once it passes 80% they need not be grown further (at procedural 256^3, growing
            // them around 2.3M changed anchors took 20 s to reach that decision).
            size_t nFree = changed;
            auto most = [&] { return nFree * 5 > na * 4; };
            growRings(
                lat, std::move(frontier), opts.localRings, opts.threaded, [&](uint32_t b) { return !isFree[b]; },
                [&](uint32_t b) {
                    if (isFree[b]) return false;
                    isFree[b] = 1;
                    ++nFree;
                    return true;
                },
                most);
            if (!most())
                for (size_t a = 0; a < na; ++a)
                    if (isFree[a]) freeAnchors.push_back(uint32_t(a));
        }
        // A local solve changes the model only where the free anchors' functions are (and
        // where an old function was replaced): elsewhere the next measurement keeps this
        // one's statistics. Worth it when few anchors are free (marking costs a cell query
        // per anchor).
        if (!freeAnchors.empty() && freeAnchors.size() * 4 < na) {
            std::vector<uint8_t> dirty(lat.cellCount(), 0);
            for (uint32_t a : freeAnchors)
                for (int32_t c : lat.cellsOverlapping(lat.support(a))) dirty[size_t(c)] = 1;
            for (size_t o = 0; o < kept.size(); ++o)
                if (!kept[o])
                    for (int32_t c : lat.cellsOverlapping(cur.support(o))) dirty[size_t(c)] = 1;
            sameAs.assign(lat.cellCount(), -1);
            forRange(lat.cellCount(), opts.threaded, 4096, [&](size_t b, size_t e) {
                for (size_t c = b; c < e; ++c) {
                    if (dirty[c]) continue;
                    const IntBox cb = lat.cellBox(c);
                    const int32_t o = cur.cellAt(openvdb::Vec3d(0.5 * (cb.lo[0] + cb.hi[0]), 0.5 * (cb.lo[1] + cb.hi[1]),
                                                                 0.5 * (cb.lo[2] + cb.hi[2])));
                    if (o >= 0 && cur.cellBox(size_t(o)).lo == cb.lo && cur.cellBox(size_t(o)).hi == cb.hi)
                        sameAs[c] = o;
                }
            });
            prevErr = std::move(err);
        }
        if (opts.log) {
            char line[160];
            std::snprintf(line, sizeof(line), "warm start in %.2f s: %zu of %zu anchors changed, %s",
                          std::chrono::duration<double>(Clock::now() - tWarm).count(), changed, na,
                          freeAnchors.empty() ? "solving all" : (std::to_string(freeAnchors.size()) + " free").c_str());
            opts.log(line);
        }
    }
    if (opts.quantise) {
        const auto tq = Clock::now();
        const double fitMax = bestErr.maxError;
        QuantisationResult qr = quantiseWithinTolerance(*best, src, range, userOptions.tolerance, bestErr, opts.threaded);
        bestErr = std::move(qr.err);
        if (opts.log) {
            char line[256];
            std::snprintf(line, sizeof(line),
                          "quantised: step %.4g%% of the range (%d trials checking %llu cells of %zu, and "
                          "one measurement; %.2f s): max error %.4g%% -> %.4g%%",
                          100.0 * qr.step / range, qr.measurements - 1, (unsigned long long)qr.candidateCells,
                          best->lattice().cellCount(),
                          std::chrono::duration<double>(Clock::now() - tq).count(), 100.0 * fitMax,
                          100.0 * bestErr.maxError);
            opts.log(line);
        }
    }
    stats.controlPoints = best->lattice().anchorCount();
    stats.maxError = bestErr.maxError;
    stats.meanError = bestErr.meanError;
    stats.rmse = bestErr.rmse;
    stats.toleranceReached = bestErr.maxError <= userOptions.tolerance;
    stats.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    best->setFitStats(stats);
    if (!domainModel.activeBlocks().empty())
        best->setBlockErrors(blockErrorsFromCells(*best, src, range, domainModel.activeBlocks(), bestErr, opts.threaded));
    return std::move(*best);
}

std::vector<float> blockErrors(const model::Attribute& attr, const SampleSource& src, double range,
                               const model::ActiveBlocks& blocks, bool threaded)
{
    const std::vector<Coord> sorted = blocks.sortedBlocks();
    std::vector<float> out(sorted.size(), 0.0f);
    const int ch = attr.channels();
    const double inv = range > 0.0 ? 1.0 / range : 0.0;
    forRange(sorted.size(), threaded, 256, [&](size_t b, size_t e) { // a Streamer per range
        auto cur = src.cursor();
        model::BezierField::Streamer stream(attr.field()); // extracts nothing into the model
        std::vector<openvdb::Vec3d> pts;
        std::vector<double> q, val;
        std::vector<uint8_t> inside;
        double v[3];
        for (size_t i = b; i < e; ++i) {
            const openvdb::CoordBBox bb = blocks.blockBox(sorted[i]);
            pts.clear();
            q.clear();
            for (auto it = bb.begin(); it; ++it)
                if (cur->at(*it, v)) {
                    pts.emplace_back((*it)[0], (*it)[1], (*it)[2]);
                    q.insert(q.end(), v, v + ch);
                }
            if (pts.empty()) continue;
            val.resize(pts.size() * size_t(ch));
            inside.resize(pts.size());
            stream.values(pts.data(), pts.size(), val.data(), inside.data());
            double sum = 0.0;
            for (size_t k = 0; k < pts.size(); ++k) sum += sampleError(val, q, k, ch);
            out[i] = float(sum / double(pts.size()) * inv);
        }
    });
    return out;
}

} // namespace fit
} // namespace tsvdb
