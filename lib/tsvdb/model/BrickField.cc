// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/model/BrickField.h>

#include <tsvdb/Exception.h>
#include <tsvdb/io/Varint.h>
#include <tsvdb/lattice/FaceMasks.h>
#include <tsvdb/math/BSpline.h>
#include <tsvdb/util/Parallel.h>

#include <Eigen/Dense>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#include <tbb/enumerable_thread_specific.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <mutex>
#include <unordered_map>

namespace tsvdb {
namespace model {

namespace {

/// Knot i of the clamped knot vector of spacing @a s on an axis [0, n] (relative to the domain
/// origin): 0 four times, s, 2s, ..., n four times. Function j has knots i = j..j+4; its
/// coefficient index is g = j - 1, so that an interior function's index is its centre knot / s.
inline int32_t levelKnot(int32_t n, int32_t s, int32_t i) { return std::min(std::max((i - 3) * s, 0), n); }

/// Coefficients w[q] of one anchor's univariate B-spline in the basis of spacing s, for the
/// functions g0 + q.
struct Alpha {
    int32_t g0 = 0;
    std::vector<double> w;
};

/// alpha for knots @a t (relative to the origin, multiples of @a s) on [0, n]: the functions
/// of spacing s supported inside [t0, t4] (the others must vanish: the basis is locally
/// linearly independent), from values at four points of every interval of the support. The
/// system is consistent (the knots are knots of the finer basis), so its residual is rounding;
/// it is checked.
Alpha solveAlpha(const std::array<int32_t, 5>& t, int32_t s, int32_t n)
{
    const int32_t L = n / s;
    std::vector<int32_t> js;
    for (int32_t j = 0; j <= L + 2; ++j) {
        const int32_t a = levelKnot(n, s, j), b = levelKnot(n, s, j + 4);
        if (a >= t[0] && b <= t[4] && a < b) js.push_back(j);
    }
    std::vector<double> pts;
    for (int32_t i = 3; i < L + 3; ++i) {
        const int32_t a = levelKnot(n, s, i), b = levelKnot(n, s, i + 1);
        if (a < t[0] || b > t[4]) continue;
        for (double f : {0.125, 0.375, 0.625, 0.875}) pts.push_back(a + f * (b - a));
    }
    if (js.empty() || pts.size() < js.size()) throw ValueError("BrickField: an anchor's knots are not knots of its block");
    Eigen::MatrixXd A(Eigen::Index(pts.size()), Eigen::Index(js.size()));
    Eigen::VectorXd rhs(Eigen::Index(pts.size()));
    const math::KnotVector tk{double(t[0]), double(t[1]), double(t[2]), double(t[3]), double(t[4])};
    for (size_t p = 0; p < pts.size(); ++p) {
        rhs[Eigen::Index(p)] = math::evalCubicBasis(tk, pts[p]).value;
        for (size_t q = 0; q < js.size(); ++q) {
            const int32_t j = js[q];
            const math::KnotVector fk{double(levelKnot(n, s, j)), double(levelKnot(n, s, j + 1)),
                                      double(levelKnot(n, s, j + 2)), double(levelKnot(n, s, j + 3)),
                                      double(levelKnot(n, s, j + 4))};
            A(Eigen::Index(p), Eigen::Index(q)) = math::evalCubicBasis(fk, pts[p]).value;
        }
    }
    const Eigen::VectorXd x = A.colPivHouseholderQr().solve(rhs);
    if (!((A * x - rhs).cwiseAbs().maxCoeff() <= 1e-10))
        throw ValueError("BrickField: an anchor's blending function is not in its block's space");
    Alpha out;
    out.g0 = js.front() - 1;
    out.w.assign(size_t(js.back() - js.front() + 1), 0.0);
    for (size_t q = 0; q < js.size(); ++q)
        out.w[size_t(js[q] - js.front())] = std::abs(x[Eigen::Index(q)]) < 1e-14 ? 0.0 : x[Eigen::Index(q)];
    return out;
}

struct KeyHash {
    size_t operator()(const std::array<int32_t, 7>& k) const
    {
        uint64_t h = 1469598103934665603ull;
        for (int32_t v : k) h = (h ^ uint32_t(v)) * 1099511628211ull;
        return size_t(h ^ (h >> 29));
    }
};

/// alpha per knot pattern, per thread. Away from the domain faces alpha only shifts with the
/// knots (by multiples of s), so it is keyed by the knots relative to t0 (a few hundred
/// patterns, found through a small direct-mapped table); at the faces, where the basis is
/// clamped, by the knots themselves. The values depend on the key alone, so the cache never
/// changes a result.
class AlphaCache {
public:
    AlphaCache() : mSlots(kSlots) {}
    /// alpha of knots @a t in the basis of spacing @a s on [0, n], g0 absolute.
    const Alpha& get(const std::array<int32_t, 5>& t, int32_t s, int32_t n, int32_t& g0)
    {
        const bool interior = t[0] > 0 && t[4] < n && t[4] - t[0] < 1024 && s < 1024;
        if (interior) {
            const uint64_t key = uint64_t(t[1] - t[0]) | uint64_t(t[2] - t[0]) << 10 | uint64_t(t[3] - t[0]) << 20 |
                                 uint64_t(t[4] - t[0]) << 30 | uint64_t(s) << 40;
            Slot& slot = mSlots[size_t((key * 0x9E3779B97F4A7C15ull) >> 52) & (kSlots - 1)];
            if (slot.key != key) {
                auto it = mInterior.find(key);
                if (it == mInterior.end()) {
                    // The pattern placed where it cannot meet a face: at 3s, on [0, t4 - t0 + 6s].
                    const std::array<int32_t, 5> u{{3 * s, t[1] - t[0] + 3 * s, t[2] - t[0] + 3 * s,
                                                    t[3] - t[0] + 3 * s, t[4] - t[0] + 3 * s}};
                    Alpha a = solveAlpha(u, s, t[4] - t[0] + 6 * s);
                    a.g0 -= 3;
                    it = mInterior.emplace(key, std::move(a)).first;
                }
                slot.key = key;
                slot.alpha = &it->second;
            }
            g0 = slot.alpha->g0 + t[0] / s;
            return *slot.alpha;
        }
        const std::array<int32_t, 7> key{{t[0], t[1], t[2], t[3], t[4], s, n}};
        auto it = mFace.find(key);
        if (it == mFace.end()) it = mFace.emplace(key, solveAlpha(t, s, n)).first;
        g0 = it->second.g0;
        return it->second;
    }

private:
    static constexpr size_t kSlots = 4096;
    struct Slot {
        uint64_t key = ~uint64_t(0);
        const Alpha* alpha = nullptr;
    };
    std::vector<Slot> mSlots;
    std::unordered_map<uint64_t, Alpha> mInterior; // node-based: pointers stay valid
    std::unordered_map<std::array<int32_t, 7>, Alpha, KeyHash> mFace;
};

/// The clamped basis near a face as polynomials: for interval k = 0, 1, 2 of the knots
/// 0, 0, 0, 0, 1, 2, ... (spacing one), the four functions non-zero there as
/// c[k][q][0] + c[k][q][1] t + c[k][q][2] t^2 + c[k][q][3] t^3 in t = x - k. The same at
/// any spacing (t is relative to it), and mirrored at the upper face. Interpolated from the
/// Cox-de Boor values at four points of the interval (the pieces are cubic).
struct FacePolynomials {
    double c[3][4][4];
    FacePolynomials()
    {
        const int32_t n = 16;
        for (int k = 0; k < 3; ++k)
            for (int q = 0; q < 4; ++q) {
                const int32_t j = k + q;
                const math::KnotVector fk{double(levelKnot(n, 1, j)), double(levelKnot(n, 1, j + 1)),
                                          double(levelKnot(n, 1, j + 2)), double(levelKnot(n, 1, j + 3)),
                                          double(levelKnot(n, 1, j + 4))};
                Eigen::Matrix4d V;
                Eigen::Vector4d b;
                for (int i = 0; i < 4; ++i) {
                    const double t = 0.25 * i;
                    for (int e = 0; e < 4; ++e) V(i, e) = std::pow(t, e);
                    b[i] = math::evalCubicBasis(fk, double(k) + t).value;
                }
                const Eigen::Vector4d cf = V.fullPivLu().solve(b);
                for (int e = 0; e < 4; ++e) c[k][q][e] = cf[e];
            }
    }
};
const FacePolynomials& facePolynomials()
{
    static const FacePolynomials table;
    return table;
}

/// Cubic B-spline weights of the four functions of spacing s non-zero on interval k at @a x
/// (relative coordinate), and their derivatives up to @a Order in index units, as float.
template <int Order>
inline void weights(double x, int32_t k, int32_t s, int32_t n, int32_t intervals, double inv, float w[3][4])
{
    if (k >= 3 && k <= intervals - 4) {
        const double t = x * inv - k, r = 1.0 - t, t2 = t * t, t3 = t2 * t;
        constexpr double sixth = 1.0 / 6.0; // a multiply: x / 6.0 compiles to a division
        w[0][0] = float(r * r * r * sixth);
        w[0][1] = float((0.5 * t3 - t2) + 4.0 * sixth);
        w[0][2] = float((-0.5 * t3 + 0.5 * t2 + 0.5 * t) + sixth);
        w[0][3] = float(t3 * sixth);
        if (Order >= 1) {
            w[1][0] = float(-0.5 * r * r * inv);
            w[1][1] = float((1.5 * t2 - 2.0 * t) * inv);
            w[1][2] = float((-1.5 * t2 + t + 0.5) * inv);
            w[1][3] = float(0.5 * t2 * inv);
        }
        if (Order >= 2) {
            const double i2 = inv * inv;
            w[2][0] = float(r * i2);
            w[2][1] = float((3.0 * t - 2.0) * i2);
            w[2][2] = float((1.0 - 3.0 * t) * i2);
            w[2][3] = float(t * i2);
        }
        return;
    }
    if (intervals >= 6) { // near one face: its polynomials (mirrored at the upper face)
        const FacePolynomials& fp = facePolynomials();
        const bool upper = k > 2;
        const double t = x * inv - k, u = upper ? 1.0 - t : t, sign = upper ? -1.0 : 1.0;
        const int kk = upper ? intervals - 1 - k : k;
        for (int q = 0; q < 4; ++q) {
            const double* c = fp.c[kk][upper ? 3 - q : q];
            w[0][q] = float(((c[3] * u + c[2]) * u + c[1]) * u + c[0]);
            if (Order >= 1) w[1][q] = float(sign * ((3.0 * c[3] * u + 2.0 * c[2]) * u + c[1]) * inv);
            if (Order >= 2) w[2][q] = float((6.0 * c[3] * u + 2.0 * c[2]) * inv * inv);
        }
        return;
    }
    for (int q = 0; q < 4; ++q) { // near both faces the knots are clamped
        const int32_t j = k + q;
        const math::KnotVector fk{double(levelKnot(n, s, j)), double(levelKnot(n, s, j + 1)), double(levelKnot(n, s, j + 2)),
                                  double(levelKnot(n, s, j + 3)), double(levelKnot(n, s, j + 4))};
        const math::BasisValue b = math::evalCubicBasis(fk, x);
        w[0][q] = float(b.value);
        if (Order >= 1) w[1][q] = float(b.d1);
        if (Order >= 2) w[2][q] = float(b.d2);
    }
}

/// Four floats (GCC / Clang vector extension: SSE on x86-64, NEON on ARM).
typedef float V4 __attribute__((vector_size(16)));

/// Four signed 16-bit integers.
typedef int16_t S4 __attribute__((vector_size(8)));

/// Four coefficients of type T at @a p (unaligned), as float.
template <typename T> inline V4 load4(const uint8_t* p);
template <> inline V4 load4<float>(const uint8_t* p)
{
    V4 v;
    std::memcpy(&v, p, sizeof(V4));
    return v;
}
template <> inline V4 load4<int16_t>(const uint8_t* p)
{
#if defined(__SSE2__)
    // Sign-extend by unpacking each int16 into the high half of an int32 and shifting back
    // (SSE2 has no pmovsxwd; GCC lowers __builtin_convertvector here to one scalar conversion
    // per element, which cost more than the whole contraction).
    const __m128i q = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(p));
    const __m128 f = _mm_cvtepi32_ps(_mm_srai_epi32(_mm_unpacklo_epi16(q, q), 16));
    V4 v;
    std::memcpy(&v, &f, sizeof(V4));
    return v;
#else
    S4 v;
    std::memcpy(&v, p, sizeof(S4));
    return __builtin_convertvector(v, V4); // exact: |q| < 2^24
#endif
}

/// sum c_xyz wx_d(x) wy_e(y) wz_f(z) for d + e + f <= Order, over the 4 x 4 x 4 coefficients
/// of @a K bricks of coefficients T at @a c + k @a stride (x fastest, rows @a sy apart, layers
/// @a sz apart; all in coefficients), in float: each row of four x values is one vector, so z
/// and y are contracted by whole rows and x by one dot product; the K sets (channels, then the
/// denominator) share the weights and the addressing. r[k]: 0 v, 1 x, 2 y, 3 z, 4 xx, 5 yy,
/// 6 zz, 7 xy, 8 xz, 9 yz.
template <int Order, int K, typename T>
inline void contract(const uint8_t* c, size_t stride, size_t sy, size_t sz, const float (&w)[3][3][4], double (*r)[10])
{
    V4 tz[K][Order + 1][4] = {};
    for (int z = 0; z < 4; ++z)
        for (int y = 0; y < 4; ++y) {
            const uint8_t* row = c + (sy * size_t(y) + sz * size_t(z)) * sizeof(T);
            for (int k = 0; k < K; ++k) {
                const V4 v = load4<T>(row + stride * size_t(k) * sizeof(T));
                for (int f = 0; f <= Order; ++f) tz[k][f][y] += v * w[2][f][z];
            }
        }
    for (int k = 0; k < K; ++k) {
        V4 ty[Order + 1][Order + 1];
        for (int f = 0; f <= Order; ++f)
            for (int e = 0; e + f <= Order; ++e)
                ty[f][e] = tz[k][f][0] * w[1][e][0] + tz[k][f][1] * w[1][e][1] + tz[k][f][2] * w[1][e][2] +
                           tz[k][f][3] * w[1][e][3];
        auto x = [&](int d, int e, int f) {
            const V4 t = ty[f][e];
            return double(t[0] * w[0][d][0] + t[1] * w[0][d][1] + t[2] * w[0][d][2] + t[3] * w[0][d][3]);
        };
        double* o = r[k];
        o[0] = x(0, 0, 0);
        if (Order >= 1) {
            o[1] = x(1, 0, 0);
            o[2] = x(0, 1, 0);
            o[3] = x(0, 0, 1);
        }
        if (Order >= 2) {
            o[4] = x(2, 0, 0);
            o[5] = x(0, 2, 0);
            o[6] = x(0, 0, 2);
            o[7] = x(1, 1, 0);
            o[8] = x(1, 0, 1);
            o[9] = x(0, 1, 1);
        }
    }
}

/// contract for a brick of @a sets coefficient sets (1 to 4).
template <int Order, typename T>
inline void contractSets(int sets, const uint8_t* c, size_t stride, size_t sy, size_t sz, const float (&w)[3][3][4],
                         double (*r)[10])
{
    switch (sets) {
    case 1: contract<Order, 1, T>(c, stride, sy, sz, w, r); break;
    case 2: contract<Order, 2, T>(c, stride, sy, sz, w, r); break;
    case 3: contract<Order, 3, T>(c, stride, sy, sz, w, r); break;
    default: contract<Order, 4, T>(c, stride, sy, sz, w, r); break;
    }
}

/// One spacing's sums over a block: the functions non-zero on it, indices g0 .. g0 + m - 1
/// per axis (x fastest), numerators per channel then the denominator.
struct Level {
    int32_t g0[3] = {0, 0, 0}, m[3] = {0, 0, 0};
    size_t vol = 0;
    std::vector<double> num, den;
    bool used = false;
};

struct Scratch {
    AlphaCache alpha;
    std::vector<uint32_t> list;
    std::vector<double> num, den;
    std::array<Level, 32> levels;
    std::vector<double> r[3], t0, t1; // refinement matrices and passes
    double quantError[kMaxChannels] = {0, 0, 0};
};

/// Add the sums @a coarse (spacing 2s) to @a fine (spacing s), refined by knot insertion: per
/// axis, coarse function G is sum_g R(g, G) fine functions, R from alpha of its knots at
/// spacing s (a band of at most three coarse functions per fine one: 1/8 (1, 6, 1) and
/// 1/2 (1, 1) inside, other weights at the clamped faces); applied as three one-axis passes.
/// The levels of a block are refined one halving at a time, coarsest first, so each is
/// refined through every finer one: the cost is that of the last, finest step.
void refineInto(const Level& coarse, Level& fine, int32_t s, int channels, Scratch& sc, const int32_t size[3])
{
    int32_t band[3][32][2]; // per axis and fine index: the coarse range [first, last]
    for (int a = 0; a < 3; ++a) {
        std::vector<double>& R = sc.r[a];
        R.assign(size_t(fine.m[a]) * size_t(coarse.m[a]), 0.0);
        for (int32_t g = 0; g < fine.m[a]; ++g) {
            band[a][g][0] = coarse.m[a];
            band[a][g][1] = -1;
        }
        for (int32_t G = 0; G < coarse.m[a]; ++G) {
            const int32_t j = coarse.g0[a] + G + 1; // coarse function index
            const int32_t S = 2 * s;
            const std::array<int32_t, 5> t{{levelKnot(size[a], S, j), levelKnot(size[a], S, j + 1), levelKnot(size[a], S, j + 2),
                                            levelKnot(size[a], S, j + 3), levelKnot(size[a], S, j + 4)}};
            int32_t a0 = 0;
            const Alpha& al = sc.alpha.get(t, s, size[a], a0);
            for (size_t q = 0; q < al.w.size(); ++q) {
                const int32_t g = a0 + int32_t(q) - fine.g0[a];
                if (g < 0 || g >= fine.m[a] || al.w[q] == 0.0) continue;
                R[size_t(g) * size_t(coarse.m[a]) + size_t(G)] = al.w[q];
                band[a][g][0] = std::min(band[a][g][0], G);
                band[a][g][1] = std::max(band[a][g][1], G);
            }
        }
    }
    const int32_t* cm = coarse.m;
    const int32_t* fm = fine.m;
    for (int c = 0; c <= channels; ++c) {
        const double* src = c < channels ? coarse.num.data() + size_t(c) * coarse.vol : coarse.den.data();
        double* dst = c < channels ? fine.num.data() + size_t(c) * fine.vol : fine.den.data();
        // x: (cm0, cm1, cm2) -> (fm0, cm1, cm2)
        sc.t0.resize(size_t(fm[0]) * size_t(cm[1]) * size_t(cm[2]));
        for (int32_t z = 0; z < cm[2]; ++z)
            for (int32_t y = 0; y < cm[1]; ++y) {
                const double* in = src + (size_t(z) * size_t(cm[1]) + size_t(y)) * size_t(cm[0]);
                double* out = sc.t0.data() + (size_t(z) * size_t(cm[1]) + size_t(y)) * size_t(fm[0]);
                for (int32_t g = 0; g < fm[0]; ++g) {
                    const double* row = sc.r[0].data() + size_t(g) * size_t(cm[0]);
                    double v = 0.0;
                    for (int32_t G = band[0][g][0]; G <= band[0][g][1]; ++G) v += row[G] * in[G];
                    out[g] = v;
                }
            }
        // y: -> (fm0, fm1, cm2)
        sc.t1.assign(size_t(fm[0]) * size_t(fm[1]) * size_t(cm[2]), 0.0);
        for (int32_t z = 0; z < cm[2]; ++z)
            for (int32_t g = 0; g < fm[1]; ++g) {
                const double* row = sc.r[1].data() + size_t(g) * size_t(cm[1]);
                double* out = sc.t1.data() + (size_t(z) * size_t(fm[1]) + size_t(g)) * size_t(fm[0]);
                for (int32_t G = band[1][g][0]; G <= band[1][g][1]; ++G) {
                    const double w = row[G];
                    const double* in = sc.t0.data() + (size_t(z) * size_t(cm[1]) + size_t(G)) * size_t(fm[0]);
                    for (int32_t x = 0; x < fm[0]; ++x) out[x] += w * in[x];
                }
            }
        // z: -> (fm0, fm1, fm2), added to the fine sums
        const size_t plane = size_t(fm[0]) * size_t(fm[1]);
        for (int32_t g = 0; g < fm[2]; ++g) {
            const double* row = sc.r[2].data() + size_t(g) * size_t(cm[2]);
            double* out = dst + size_t(g) * plane;
            for (int32_t G = band[2][g][0]; G <= band[2][g][1]; ++G) {
                const double w = row[G];
                const double* in = sc.t1.data() + size_t(G) * plane;
                for (size_t i = 0; i < plane; ++i) out[i] += w * in[i];
            }
        }
    }
}

/// The knots of the real anchors of a run of ascending anchor keys, sharing the knot walks of
/// anchors along one lattice line. Along an axis, an anchor's knots are its two neighbours
/// each side in the sorted set of faces that the (up to four) leaf columns around its line
/// have there (LeafLocator::vertexKnots). When the previous anchor Q on the line has its next
/// face at this anchor P, P's knots are Q's shifted by one and a single step beyond Q's last:
///   K_P = {K_Q[1], K_Q[2], P, K_Q[4], step(K_Q[4])}
/// (4 leaf lookups instead of the about 32 of a walk; an anchor known on two axes walks the
/// third alone, 16). Keys are x-major, then y, then z: the
/// previous anchor on a z line is the previous anchor; on a y line it is held per z within
/// an x plane, on an x line per (y, z) in a direct-mapped table. Each entry is tagged with its
/// line and the run, so a stale or colliding entry only costs a full walk: the knots are the
/// walk's whatever the runs, and so do not depend on the thread count.
class LineKnots {
public:
    void start(const lattice::LeafLocator& locator, const lattice::IntBox& dom, uint32_t run)
    {
        mLocator = &locator;
        mDom = dom;
        mRun = run + 1;
        mZ.run = 0;
        const size_t ez = size_t(dom.hi[2] - dom.lo[2]) + 1, ey = size_t(dom.hi[1] - dom.lo[1]) + 1;
        if (mY.size() != ez) mY.assign(ez, Entry());
        size_t n = 1;
        while (n < ey * ez && n < (size_t(1) << 18)) n <<= 1;
        if (mX.size() != n) mX.assign(n, Entry());
    }

    void knots(const lattice::Coord& p, std::array<lattice::IntKnots, 3>& out)
    {
        const int32_t ry = p[1] - mDom.lo[1], rz = p[2] - mDom.lo[2];
        Entry* e[3] = {&mX[(size_t(ry) * size_t(mDom.hi[2] - mDom.lo[2] + 1) + size_t(rz)) & (mX.size() - 1)],
                       &mY[size_t(rz)], &mZ};
        // The line along axis a through p: its other two coordinates.
        const int32_t u[3] = {p[1], p[0], p[0]}, v[3] = {p[2], p[2], p[1]};
        // A uniform neighbourhood gives the knots without a lookup (they are the lines' too).
        std::array<lattice::IntKnots, 3> k;
        if (mLocator->uniformKnots(p, k)) {
            for (int a = 0; a < 3; ++a) e[a]->set(mRun, u[a], v[a], k[size_t(a)]);
            out = k;
            return;
        }
        bool h[3];
        int known = 0;
        for (int a = 0; a < 3; ++a) known += (h[a] = e[a]->follows(mRun, u[a], v[a], p[a])) ? 1 : 0;
        if (known >= 2) { // a walk along the one other axis, if any
            for (int a = 0; a < 3; ++a) {
                if (h[a]) {
                    e[a]->shift(p, a, *mLocator);
                    continue;
                }
                lattice::Coord q = p;
                const int32_t down = mLocator->step(p, a, -1), up = mLocator->step(p, a, +1);
                q[a] = down;
                const int32_t down2 = mLocator->step(q, a, -1);
                q[a] = up;
                const int32_t up2 = mLocator->step(q, a, +1);
                e[a]->set(mRun, u[a], v[a], {{down2, down, p[a], up, up2}});
            }
        } else {
            mLocator->vertexKnots(p, k);
            for (int a = 0; a < 3; ++a) e[a]->set(mRun, u[a], v[a], k[size_t(a)]);
        }
        out = {{e[0]->k, e[1]->k, e[2]->k}};
    }

private:
    struct Entry {
        uint32_t run = 0;
        int32_t u = 0, v = 0; ///< the line: the anchor's other two coordinates
        lattice::IntKnots k{{0, 0, 0, 0, 0}};
        /// Whether this holds the anchor before position @a w on line (u, v), with its next face at w.
        bool follows(uint32_t r, int32_t lu, int32_t lv, int32_t w) const
        {
            return run == r && u == lu && v == lv && k[3] == w;
        }
        void set(uint32_t r, int32_t lu, int32_t lv, const lattice::IntKnots& kn)
        {
            run = r;
            u = lu;
            v = lv;
            k = kn;
        }
        void shift(const lattice::Coord& p, int axis, const lattice::LeafLocator& loc)
        {
            lattice::Coord q = p;
            q[axis] = k[4];
            k = {{k[1], k[2], p[axis], k[4], loc.step(q, axis, +1)}};
        }
    };
    const lattice::LeafLocator* mLocator = nullptr;
    lattice::IntBox mDom;
    uint32_t mRun = 0;
    Entry mZ;
    std::vector<Entry> mY, mX;
};

/// An anchor whose knots are not uniform at its spacing: its knots as distances from its
/// position (the middle knot), per axis p - d0, p - d1, p, p + d2, p + d3.
struct Other {
    uint16_t d[3][4];
};

/// An irregular anchor's knots in 8 bytes: its 12 knot steps (per axis k1 - k0, k2 - k1,
/// k3 - k2, k4 - k3) in 5 bits each, 0 for a step of 0 (knots repeated at a domain face) and
/// c for a step of 2^(c - 1). Octree knot steps are such: a knot is where a leaf edge (a power
/// of two, leaves aligned to it) divides the coordinate, so the step to the next is the
/// smallest leaf edge around the line there, and the clamping at a face only shortens a
/// step to 0. Anchors whose steps are not all of that form (none are expected) keep their
/// 24 bytes in a side table: bit 63 set, the low bits its index there.
namespace packed {
constexpr uint64_t kWide = uint64_t(1) << 63;

/// The code of step @a s: 0, or 1 + log2 s for a power of two below 2^31; -1 otherwise.
inline int stepCode(int32_t s)
{
    if (s == 0) return 0;
    if (s < 0 || (s & (s - 1)) != 0) return -1;
    return 1 + __builtin_ctz(uint32_t(s));
}

/// @a ot packed, or false when a step has no code.
inline bool pack(const Other& ot, uint64_t& word)
{
    word = 0;
    int field = 0;
    for (int ax = 0; ax < 3; ++ax) {
        const uint16_t* d = ot.d[ax];
        const int32_t steps[4] = {int32_t(d[0]) - int32_t(d[1]), int32_t(d[1]), int32_t(d[2]),
                                  int32_t(d[3]) - int32_t(d[2])};
        for (int32_t st : steps) {
            const int c = stepCode(st);
            if (c < 0) return false;
            word |= uint64_t(c) << (5 * field++);
        }
    }
    return true;
}

inline int32_t step(uint64_t word, int field)
{
    const uint32_t c = uint32_t(word >> (5 * field)) & 31u;
    return c == 0 ? 0 : int32_t(1) << (c - 1);
}

inline Other unpack(uint64_t word)
{
    Other ot;
    for (int ax = 0; ax < 3; ++ax) {
        const int32_t s0 = step(word, 4 * ax), s1 = step(word, 4 * ax + 1), s2 = step(word, 4 * ax + 2),
                      s3 = step(word, 4 * ax + 3);
        ot.d[ax][0] = uint16_t(s0 + s1);
        ot.d[ax][1] = uint16_t(s1);
        ot.d[ax][2] = uint16_t(s2);
        ot.d[ax][3] = uint16_t(s2 + s3);
    }
    return ot;
}
} // namespace packed
/// An anchor's spec: log2 of its spacing in bits 0-3, and kUniform when its knots are uniform
/// at that spacing (its function is then the one basis function centred on it).
constexpr uint8_t kUniform = 16;
constexpr int kKeyBits = lattice::TLattice::kAnchorKeyBits;
constexpr uint64_t kKeyMask = (uint64_t(1) << kKeyBits) - 1;
constexpr size_t npos = ~size_t(0);

/// Bytes of a rational brick's per-cell unity mask (one bit per cell, after its coefficient
/// sets), for a brick of @a m coefficients per axis.
inline size_t unityMaskBytes(const int32_t m[3])
{
    return (size_t(m[0] - 3) * size_t(m[1] - 3) * size_t(m[2] - 3) + 7) / 8;
}

/// Per-cell upper bounds of a brick (after its coefficient sets and unity mask, 4-aligned):
/// per channel a float base and a float unit, then per channel one byte per cell, the
/// cell's bound being base + unit x byte. A float brick with a denominator (one near zero)
/// has none: no bound there is worth its margin.
inline size_t cellCount(const int32_t m[3]) { return size_t(m[0] - 3) * size_t(m[1] - 3) * size_t(m[2] - 3); }
inline size_t boundsOffset(const int32_t m[3], int sets, size_t bytes, bool rational)
{
    const size_t vol = size_t(m[0]) * size_t(m[1]) * size_t(m[2]);
    return (vol * size_t(sets) * bytes + (rational ? unityMaskBytes(m) : 0) + 3) & ~size_t(3);
}
inline size_t boundsBytes(const int32_t m[3], int channels) { return size_t(channels) * (8 + cellCount(m)); }

/// An anchor's position relative to the origin, from its key.
inline void relativePosition(uint64_t key, int32_t rel[3])
{
    key >>= 5;
    rel[0] = int32_t(key >> (2 * kKeyBits));
    rel[1] = int32_t((key >> kKeyBits) & kKeyMask);
    rel[2] = int32_t(key & kKeyMask);
}

} // namespace

/// What a block's brick is summed from: per anchor its key, control values, spec and, for the
/// irregular ones, its knots (in anchor order; other(a) = otherBase[a / 64] + the others
/// before a in its group of 64, otherBits). A block reads a key and a byte per anchor, 8
/// more per irregular one.
struct BrickField::Sources {
    int channels = 1;
    const uint64_t* keys = nullptr;
    const double* control = nullptr; ///< anchor-major (control[a * channels + c]), or
    const float* controlF = nullptr;  ///< the same in float when every value is a float
    std::vector<uint64_t> ownKeys;    ///< a lazy field's own (keys and control point there)
    std::vector<double> ownControl;
    std::vector<float> ownControlF;
    /// A lazy field's positions once it is built, in half the bytes of the keys (which only
    /// its build needs whole): per anchor y << 16 | z, and per x the first anchor there
    /// (xStart[x] .. xStart[x + 1]; the keys are x-major). keys is then null.
    std::vector<uint32_t> yz;
    std::vector<uint32_t> xStart;

    /// Replace the keys by yz and xStart (when y and z fit 16 bits).
    void compactKeys(const int32_t size[3], bool threaded)
    {
        if (size[1] > 65535 || size[2] > 65535) return;
        const size_t n = ownKeys.size();
        yz.resize(n);
        xStart.assign(size_t(size[0]) + 2, uint32_t(n));
        util::forRange(n, threaded, 1 << 16, [&](size_t b, size_t e) {
            int32_t rel[3];
            for (size_t a = b; a < e; ++a) {
                relativePosition(ownKeys[a], rel);
                yz[a] = uint32_t(rel[1]) << 16 | uint32_t(rel[2]);
                // the first anchor of its x: one writer per x
                if (a == 0 || (ownKeys[a - 1] >> (2 * kKeyBits + 5)) != (ownKeys[a] >> (2 * kKeyBits + 5)))
                    xStart[size_t(rel[0])] = uint32_t(a);
            }
        });
        for (size_t x = xStart.size() - 1; x-- > 0;) xStart[x] = std::min(xStart[x], xStart[x + 1]);
        std::vector<uint64_t>().swap(ownKeys);
        keys = nullptr;
    }
    /// Positions of ascending anchors: x advances with them (yz and xStart), or the key's.
    struct Cursor {
        int32_t x = -1;
    };
    void position(uint32_t a, Cursor& cur, int32_t rel[3]) const
    {
        if (keys) return relativePosition(keys[a], rel);
        if (cur.x < 0 || a < xStart[size_t(cur.x)])
            cur.x = int32_t(std::upper_bound(xStart.begin(), xStart.end(), a) - xStart.begin()) - 1;
        while (a >= xStart[size_t(cur.x) + 1]) ++cur.x;
        rel[0] = cur.x;
        rel[1] = int32_t(yz[a] >> 16);
        rel[2] = int32_t(yz[a] & 0xFFFF);
    }

    double value(size_t a, int c) const
    {
        const size_t i = a * size_t(channels) + size_t(c);
        return controlF ? double(controlF[i]) : control[i];
    }
    std::vector<uint8_t> spec;
    std::vector<uint64_t> otherBits;
    std::vector<uint32_t> otherBase;
    std::vector<uint64_t> others; ///< packed::pack words
    std::vector<Other> wide;      ///< the irregular knots that do not pack (packed::kWide)

    uint64_t otherWord(size_t a) const
    {
        const uint64_t below = otherBits[a >> 6] & ((uint64_t(1) << (a & 63)) - 1);
        return others[otherBase[a >> 6] + uint32_t(__builtin_popcountll(below))];
    }
    Other otherOf(size_t a) const
    {
        const uint64_t w = otherWord(a);
        return (w & packed::kWide) ? wide[size_t(w & ~packed::kWide)] : packed::unpack(w);
    }
    /// The knots of irregular anchor @a ot at @a rel (relative to the origin) on axis @a ax.
    static std::array<int32_t, 5> otherKnots(const Other& ot, const int32_t rel[3], int ax)
    {
        const uint16_t* d = ot.d[ax];
        return std::array<int32_t, 5>{{rel[ax] - d[0], rel[ax] - d[1], rel[ax], rel[ax] + d[2], rel[ax] + d[3]}};
    }
    /// The support of anchor @a a, relative to the origin: [lo, hi) per axis.
    void supportOf(size_t a, int32_t lo[3], int32_t hi[3]) const
    {
        int32_t rel[3];
        relativePosition(keys[a], rel);
        if (spec[a] & kUniform) {
            const int32_t h = 2 << (spec[a] & 15);
            for (int ax = 0; ax < 3; ++ax) {
                lo[ax] = rel[ax] - h;
                hi[ax] = rel[ax] + h;
            }
        } else {
            const uint64_t w = otherWord(a);
            if (w & packed::kWide) {
                const Other& ot = wide[size_t(w & ~packed::kWide)];
                for (int ax = 0; ax < 3; ++ax) {
                    lo[ax] = rel[ax] - ot.d[ax][0];
                    hi[ax] = rel[ax] + ot.d[ax][3];
                }
            } else { // the outer knots only: the first two steps below, the last two above
                for (int ax = 0; ax < 3; ++ax) {
                    lo[ax] = rel[ax] - packed::step(w, 4 * ax) - packed::step(w, 4 * ax + 1);
                    hi[ax] = rel[ax] + packed::step(w, 4 * ax + 2) + packed::step(w, 4 * ax + 3);
                }
            }
        }
    }
    /// Whether the anchors of @a list (not empty) all have the same values: then the field is
    /// that value on the block (a convex combination of them), and @a blk says so.
    bool sameValues(const std::vector<uint32_t>& list, Block& blk) const
    {
        for (int c = 0; c < channels; ++c) {
            const double v0 = value(list.front(), c);
            for (size_t i = 1; i < list.size(); ++i)
                if (value(list[i], c) != v0) return false;
        }
        blk.flags = kConstant;
        for (int c = 0; c < channels; ++c) blk.value[c] = float(value(list.front(), c));
        return true;
    }
    /// Sum block @a blk (index box @a box of field @a f) from its anchors (sc.list,
    /// ascending); its brick is appended to @a store and its offset there returned (npos for
    /// none: a constant block).
    size_t sum(const BrickField& f, const lattice::IntBox& box, Scratch& sc, Block& blk, std::vector<uint8_t>& store) const;
    /// The per-cell upper bounds of brick @a data (block @a blk, @a m coefficients per axis)
    /// at @a out (see boundsOffset).
    void writeCellBounds(const Block& blk, const uint8_t* data, const int32_t m[3], int nch, uint8_t* out,
                         Scratch& sc) const;
    size_t bytes() const
    {
        return ownKeys.capacity() * sizeof(uint64_t) + (yz.capacity() + xStart.capacity()) * sizeof(uint32_t) +
               ownControl.capacity() * sizeof(double) +
               ownControlF.capacity() * sizeof(float) + spec.capacity() +
               otherBits.capacity() * sizeof(uint64_t) + otherBase.capacity() * sizeof(uint32_t) +
               others.capacity() * sizeof(uint64_t) + wide.capacity() * sizeof(Other);
    }
};

/// A lazy field's pending blocks: their anchor lists (ascending anchor indices as LEB128
/// deltas, in one buffer per slab of blocks along x), the range of their anchors' values
/// (Bounds::Cheap), and the bricks summed so far, each published once by an atomic pointer.
struct BrickField::Lazy {
    Sources src;
    std::vector<std::vector<uint8_t>> lists;
    std::vector<uint64_t> listAt;   ///< per block: offset in its slab's list buffer
    std::vector<uint32_t> listCount; ///< per block: anchors in its list
    std::vector<float> hull;        ///< per block: least value per channel, then greatest
    struct Built {
        Block block;
        std::vector<uint8_t> data;
    };
    std::unique_ptr<std::atomic<const Built*>[]> built;
    std::unique_ptr<std::unique_ptr<Built>[]> owned;
    std::array<std::mutex, 64> locks; ///< block i is summed under locks[i % 64]
    tbb::enumerable_thread_specific<Scratch> scratch;
    /// Counts of the blocks summed (under statsMutex).
    mutable std::mutex statsMutex;
    size_t pending = 0, summed = 0, bricks = 0, coefficients = 0, rational = 0, quantised = 0, bytes = 0;
    std::array<double, kMaxChannels> quantError{{0, 0, 0}};

    size_t fixedBytes() const
    {
        size_t b = src.bytes() + listAt.capacity() * sizeof(uint64_t) + listCount.capacity() * sizeof(uint32_t) +
                   hull.capacity() * sizeof(float) + listAt.size() * (sizeof(void*) * 2);
        for (const auto& l : lists) b += l.capacity();
        return b;
    }
};

BrickField::BrickField() = default;
BrickField::~BrickField() = default;
BrickField::BrickField(BrickField&&) noexcept = default;
BrickField& BrickField::operator=(BrickField&&) noexcept = default;

size_t BrickField::Sources::sum(const BrickField& f, const lattice::IntBox& box, Scratch& sc, Block& blk,
                                std::vector<uint8_t>& store) const
{
    if (sc.list.empty()) { // cannot happen inside a lattice's domain; the field is 0
        blk.flags = kConstant;
        return npos;
    }
    // The block's spacing is the finest of its anchors'. Each anchor is summed at its own
    // spacing (one coefficient for most, whatever the block's spacing), and each coarser sum
    // is then refined to the block's spacing, axis by axis, by knot insertion: a coarse
    // anchor costs a few operations, not the hundreds of fine coefficients its function covers.
    // A block's anchors are scattered over the per-anchor arrays (keys are x-major: they come
    // from a dozen x planes), so this first pass prefetches what the later ones read, well
    // ahead: their cache misses overlap instead of following one another.
    constexpr size_t kAhead = 48;
    const size_t na = sc.list.size();
    const uint32_t* li = sc.list.data();
    auto prefetch = [&](uint32_t a) {
        __builtin_prefetch(spec.data() + a);
        if (controlF) __builtin_prefetch(controlF + size_t(a) * size_t(channels));
        else __builtin_prefetch(control + size_t(a) * size_t(channels));
        if (!yz.empty()) __builtin_prefetch(yz.data() + a);
        else if (keys) __builtin_prefetch(keys + a);
    };
    for (size_t i = 0; i < std::min(na, kAhead); ++i) prefetch(li[i]);
    int shift = 30, top = 0;
    for (size_t i = 0; i < na; ++i) {
        if (i + kAhead < na) prefetch(li[i + kAhead]);
        const int l = spec[li[i]] & 15;
        shift = std::min(shift, l);
        top = std::max(top, l);
    }
    // Every anchor meeting the block has the same value: the field is that value there, as
    // outside and deep inside a fog volume.
    if (sameValues(sc.list, blk)) return npos;
    const lattice::Coord& origin = f.mOrigin;
    const int32_t* size = f.mSize.data();
    blk.shift = uint8_t(shift);
    Level* fine = nullptr;
    for (int l = shift; l <= top; ++l) {
        Level& L = sc.levels[size_t(l)];
        const int32_t sl = 1 << l;
        L.vol = 1;
        for (int a = 0; a < 3; ++a) {
            // Functions of spacing sl non-zero on the block: intervals k0..k1, indices k0-1..k1+2.
            const int32_t k0 = (box.lo[a] - origin[a]) / sl, k1 = (box.hi[a] - origin[a] - 1) / sl;
            L.g0[a] = k0 - 1;
            L.m[a] = k1 - k0 + 4;
            L.vol *= size_t(L.m[a]);
        }
        L.num.assign(L.vol * size_t(channels), 0.0);
        L.den.assign(L.vol, 0.0);
        L.used = false;
        if (l == shift) fine = &L;
    }
    Cursor cursor;
    for (uint32_t ai : sc.list) {
        const int l = spec[ai] & 15;
        Level& L = sc.levels[size_t(l)];
        L.used = true;
        double p[kMaxChannels];
        for (int c = 0; c < channels; ++c) p[c] = value(ai, c);
        int32_t rel[3];
        position(ai, cursor, rel);
        if (spec[ai] & kUniform) { // one function, at the anchor
            int32_t q[3];
            bool inside = true;
            for (int ax = 0; ax < 3; ++ax) {
                q[ax] = (rel[ax] >> l) - L.g0[ax];
                inside = inside && q[ax] >= 0 && q[ax] < L.m[ax];
            }
            if (!inside) continue;
            const size_t i = (size_t(q[2]) * size_t(L.m[1]) + size_t(q[1])) * size_t(L.m[0]) + size_t(q[0]);
            L.den[i] += 1.0;
            for (int c = 0; c < channels; ++c) L.num[size_t(c) * L.vol + i] += p[c];
            continue;
        }
        const Other ot = otherOf(ai);
        const Alpha* al[3];
        int32_t a0[3];
        for (int ax = 0; ax < 3; ++ax) al[ax] = &sc.alpha.get(otherKnots(ot, rel, ax), 1 << l, size[ax], a0[ax]);
        int32_t lo[3], hi[3];
        bool empty = false;
        for (int ax = 0; ax < 3; ++ax) {
            lo[ax] = std::max(a0[ax], L.g0[ax]);
            hi[ax] = std::min(a0[ax] + int32_t(al[ax]->w.size()), L.g0[ax] + L.m[ax]);
            empty = empty || lo[ax] >= hi[ax];
        }
        if (empty) continue;
        for (int32_t z = lo[2]; z < hi[2]; ++z)
            for (int32_t y = lo[1]; y < hi[1]; ++y) {
                const double wyz = al[2]->w[size_t(z - a0[2])] * al[1]->w[size_t(y - a0[1])];
                const size_t row = (size_t(z - L.g0[2]) * size_t(L.m[1]) + size_t(y - L.g0[1])) * size_t(L.m[0]);
                for (int32_t x = lo[0]; x < hi[0]; ++x) {
                    const double w = wyz * al[0]->w[size_t(x - a0[0])];
                    const size_t i = row + size_t(x - L.g0[0]);
                    L.den[i] += w;
                    for (int c = 0; c < channels; ++c) L.num[size_t(c) * L.vol + i] += w * p[c];
                }
            }
    }
    for (int l = top; l > shift; --l) {
        Level& L = sc.levels[size_t(l)];
        if (!L.used) continue;
        Level& F = sc.levels[size_t(l - 1)];
        refineInto(L, F, 1 << (l - 1), channels, sc, size);
        F.used = true;
    }
    const int32_t* m = fine->m;
    const size_t vol = fine->vol;
    for (int a = 0; a < 3; ++a) blk.dims[a] = uint8_t(m[a]);
    sc.num.swap(fine->num);
    sc.den.swap(fine->den);
    // Constant where every coefficient ratio N_g / D_g is the same value v (then N = v D):
    // outside a fog volume, say, where N is zero whatever D is.
    bool unity = true, constant = true;
    for (size_t i = 0; i < vol && unity; ++i) unity = std::abs(sc.den[i] - 1.0) <= 1e-12;
    for (int c = 0; c < channels && constant; ++c) {
        const double* nc = sc.num.data() + size_t(c) * vol;
        double v = 0.0;
        size_t i = 0;
        while (i < vol && !(sc.den[i] > 0.0)) ++i;
        if (i < vol) v = nc[i] / sc.den[i];
        for (size_t j = 0; j < vol && constant; ++j) constant = std::abs(nc[j] - v * sc.den[j]) <= 1e-12 * (1.0 + std::abs(v));
        blk.value[c] = float(v);
    }
    if (constant) {
        blk.flags = kConstant;
        return npos;
    }
    blk.flags = unity ? 0 : kRational;
    // 16 bits per coefficient, unless the denominator comes near zero (see the header).
    const int sets = channels + (unity ? 0 : 1);
    double dmin = 1.0;
    if (!unity)
        for (size_t i = 0; i < vol; ++i) dmin = std::min(dmin, sc.den[i]);
    const bool quantise = dmin >= 1.0 / 16;
    const size_t bytes = quantise ? sizeof(int16_t) : sizeof(float);
    const size_t at = (store.size() + 3) & ~size_t(3);
    const bool bounded = unity || quantise;
    const size_t boundsAt = boundsOffset(m, sets, bytes, !unity);
    store.resize(at + boundsAt + (bounded ? boundsBytes(m, channels) : 0));
    uint8_t* dst = store.data() + at;
    if (!unity) {
        // Per cell, whether the 64 denominator coefficients of its functions are all one:
        // there the field is the numerator alone (exactly, where the sums are), and
        // evaluation skips the denominator and the division.
        uint8_t* mask = dst + vol * size_t(sets) * bytes;
        std::memset(mask, 0, unityMaskBytes(m));
        const size_t sy = size_t(m[0]), sz = sy * size_t(m[1]);
        size_t cell = 0;
        for (int32_t cz = 0; cz < m[2] - 3; ++cz)
            for (int32_t cy = 0; cy < m[1] - 3; ++cy)
                for (int32_t cx = 0; cx < m[0] - 3; ++cx, ++cell) {
                    bool one = true;
                    for (int32_t z = cz; z < cz + 4 && one; ++z)
                        for (int32_t y = cy; y < cy + 4 && one; ++y)
                            for (int32_t x = cx; x < cx + 4 && one; ++x)
                                one = std::abs(sc.den[size_t(x) + sy * size_t(y) + sz * size_t(z)] - 1.0) <= 1e-12;
                    if (one) mask[cell >> 3] |= uint8_t(1u << (cell & 7));
                }
    }
    double err[kMaxChannels + 1] = {0, 0, 0, 0};
    for (int k = 0; k < sets; ++k) {
        const double* src = k < channels ? sc.num.data() + size_t(k) * vol : sc.den.data();
        uint8_t* out = dst + size_t(k) * vol * bytes;
        if (!quantise) {
            for (size_t i = 0; i < vol; ++i) {
                const float fv = float(src[i]);
                std::memcpy(out + i * sizeof(float), &fv, sizeof(float));
            }
            continue;
        }
        double mn = src[0], mx = src[0];
        for (size_t i = 1; i < vol; ++i) {
            mn = std::min(mn, src[i]);
            mx = std::max(mx, src[i]);
        }
        // c = lo + scale (q + 32767): the set's least coefficient is exact when float is.
        const float lo = float(mn), scale = float((mx - double(lo)) / 65534.0);
        blk.lo[k] = lo;
        blk.scale[k] = scale;
        const double inv = scale > 0.0f ? 1.0 / double(scale) : 0.0;
        for (size_t i = 0; i < vol; ++i) {
            // Nearest step (ties up) of a non-negative number: truncation, no libm call.
            const double u = std::min(double(int64_t(std::max((src[i] - lo) * inv, 0.0) + 0.5)), 65534.0);
            const int16_t v = int16_t(u - 32767.0);
            std::memcpy(out + i * sizeof(int16_t), &v, sizeof(int16_t));
            err[k] = std::max(err[k], std::abs(double(lo) + double(scale) * u - src[i]));
        }
    }
    if (quantise) {
        blk.flags |= kQuantised;
        // The bound of the value's error: convex weights (see the header).
        double dq = 1.0;
        if (!unity) {
            dq = std::numeric_limits<double>::infinity();
            for (size_t i = 0; i < vol; ++i) dq = std::min(dq, coefficient(blk, dst, vol, channels, i));
        }
        for (int c = 0; c < channels; ++c) {
            double bound = err[c];
            if (!unity) {
                double rmax = 0.0;
                const double* nc = sc.num.data() + size_t(c) * vol;
                for (size_t i = 0; i < vol; ++i) rmax = std::max(rmax, std::abs(nc[i] / sc.den[i]));
                bound = (err[c] + rmax * err[channels]) / dq;
            }
            sc.quantError[c] = std::max(sc.quantError[c], bound);
        }
    }
    if (bounded) writeCellBounds(blk, dst, m, channels, dst + boundsAt, sc);
    blk.boundsAt = bounded ? uint32_t(boundsAt) : 0;
    return at;
}

void BrickField::Sources::writeCellBounds(const Block& blk, const uint8_t* data, const int32_t m[3], int nch,
                                          uint8_t* out, Scratch& sc) const
{
    // Each cell's value is a convex combination of the coefficient ratios N_g / D_g of its
    // 4 x 4 x 4 functions (the file comment), as stored: their maximum, a sliding maximum of
    // width four along each axis in turn, bounds it. The margin covers the float rounding of
    // the contraction (about 1e-6 of the coefficients' magnitude; 16 times that through a
    // quantised denominator, which is at least 1/16: only quantised rational bricks get here).
    const bool rational = (blk.flags & kRational) != 0;
    const size_t vol = size_t(m[0]) * size_t(m[1]) * size_t(m[2]), cells = cellCount(m);
    const size_t sy = size_t(m[0]), sz = sy * size_t(m[1]);
    const int32_t c0 = m[0] - 3, c1 = m[1] - 3, c2 = m[2] - 3;
    uint8_t* q = out + size_t(nch) * 8;
    std::vector<double>& r = sc.t0;
    std::vector<double>& t = sc.t1;
    for (int c = 0; c < nch; ++c) {
        uint8_t* qc = q + size_t(c) * cells;
        r.resize(vol);
        double big = 0.0;
        for (size_t i = 0; i < vol; ++i) {
            const double n = coefficient(blk, data, vol, c, i);
            const double d = rational ? coefficient(blk, data, vol, nch, i) : 1.0;
            r[i] = d > 0.0 ? n / d : -std::numeric_limits<double>::infinity(); // D_g = 0: N_g = 0, no weight
            if (d > 0.0) big = std::max(big, std::abs(r[i]));
        }
        // Sliding maxima: x into t (c0 x m1 x m2), y into r (c0 x c1 x m2), z into t (cells).
        t.resize(vol);
        for (int32_t z = 0; z < m[2]; ++z)
            for (int32_t y = 0; y < m[1]; ++y) {
                const double* row = r.data() + size_t(y) * sy + size_t(z) * sz;
                double* o = t.data() + (size_t(z) * size_t(m[1]) + size_t(y)) * size_t(c0);
                for (int32_t x = 0; x < c0; ++x)
                    o[x] = std::max(std::max(row[x], row[x + 1]), std::max(row[x + 2], row[x + 3]));
            }
        for (int32_t z = 0; z < m[2]; ++z)
            for (int32_t y = 0; y < c1; ++y)
                for (int32_t x = 0; x < c0; ++x) {
                    const double* col = t.data() + (size_t(z) * size_t(m[1]) + size_t(y)) * size_t(c0) + size_t(x);
                    r[(size_t(z) * size_t(c1) + size_t(y)) * size_t(c0) + size_t(x)] =
                        std::max(std::max(col[0], col[size_t(c0)]), std::max(col[2 * size_t(c0)], col[3 * size_t(c0)]));
                }
        const size_t layer = size_t(c0) * size_t(c1);
        double lo = std::numeric_limits<double>::infinity(), hi = -lo;
        for (int32_t z = 0; z < c2; ++z)
            for (size_t i = 0; i < layer; ++i) {
                const double* col = r.data() + size_t(z) * layer + i;
                const double v = std::max(std::max(col[0], col[layer]), std::max(col[2 * layer], col[3 * layer]));
                t[size_t(z) * layer + i] = v;
                lo = std::min(lo, v);
                hi = std::max(hi, v);
            }
        const double margin = (rational ? 2e-5 : 2e-6) * (big + (hi - lo)) + 1e-30;
        hi += margin;
        // base rounded down to float, unit up, so that base + 255 unit >= hi.
        float base = float(lo);
        if (double(base) > lo) base = std::nextafter(base, -std::numeric_limits<float>::infinity());
        float unit = float((hi - double(base)) / 255.0);
        while (double(base) + 255.0 * double(unit) < hi) unit = std::nextafter(unit, std::numeric_limits<float>::infinity());
        for (size_t i = 0; i < cells; ++i) {
            const double need = t[i] + margin;
            int b = unit > 0.0f ? int(std::ceil((need - double(base)) / double(unit))) : 0;
            b = std::min(std::max(b, 0), 255);
            while (b < 255 && double(base) + double(unit) * b < need) ++b;
            qc[i] = uint8_t(b);
        }
        std::memcpy(out + size_t(c) * 8, &base, 4);
        std::memcpy(out + size_t(c) * 8 + 4, &unit, 4);
    }
}

void BrickField::build(const lattice::TLattice& lat, const double* control, int channels, bool threaded)
{
    if (!lat.hasAnchorKeys()) throw ValueError("BrickField: the lattice has no anchor keys (build() or buildKeys() it)");
    const lattice::LeafLocator locator(lat, threaded);
    build(locator, lat.anchorKeys(), lat.domain(), lat.rootSize(), control, channels, threaded);
}

void BrickField::build(const lattice::LeafLocator& locator, const std::vector<uint64_t>& keys,
                       const lattice::IntBox& dom, int32_t rootSize, const double* control, int channels,
                       bool threaded)
{
    if (channels < 1 || channels > kMaxChannels) throw ValueError("BrickField: bad channel count");
    Sources src;
    src.channels = channels;
    src.keys = keys.data();
    src.control = control;
    buildFrom(locator, keys, dom, rootSize, src, nullptr, threaded);
}

void BrickField::buildLazy(const lattice::LeafLocator& locator, std::vector<uint64_t> keys, const lattice::IntBox& dom,
                           int32_t rootSize, std::vector<double> control, int channels, bool threaded)
{
    if (channels < 1 || channels > kMaxChannels) throw ValueError("BrickField: bad channel count");
    if (control.size() != keys.size() * size_t(channels))
        throw ValueError("BrickField: expected " + std::to_string(keys.size() * size_t(channels)) + " control values, got " +
                         std::to_string(control.size()));
    std::unique_ptr<Lazy> lz(new Lazy);
    Sources& src = lz->src;
    src.channels = channels;
    src.ownKeys = std::move(keys);
    src.keys = src.ownKeys.data();
    // Half the bytes when every value is a float (a Float32 attribute's are).
    bool single = true;
    for (size_t i = 0; i < control.size() && single; ++i) single = double(float(control[i])) == control[i];
    if (single) {
        src.ownControlF.assign(control.begin(), control.end());
        std::vector<double>().swap(control);
        src.controlF = src.ownControlF.data();
    } else {
        src.ownControl = std::move(control);
        src.control = src.ownControl.data();
    }
    buildFrom(locator, src.ownKeys, dom, rootSize, src, std::move(lz), threaded);
    mLazy->src.compactKeys(mSize.data(), threaded);
}

void BrickField::buildFrom(const lattice::LeafLocator& locator, const std::vector<uint64_t>& keys,
                           const lattice::IntBox& dom, int32_t rootSize, Sources& src, std::unique_ptr<Lazy> lz,
                           bool threaded)
{
    const int channels = src.channels;
    mChannels = channels;
    mOrigin = dom.lo;
    for (int a = 0; a < 3; ++a) {
        mSize[size_t(a)] = dom.hi[a] - dom.lo[a];
        mBlockCounts[size_t(a)] = (mSize[size_t(a)] + 7) / 8;
    }
    const size_t nb = size_t(mBlockCounts[0]) * size_t(mBlockCounts[1]) * size_t(mBlockCounts[2]);
    mBlocks.assign(nb, Block());
    mStore.assign(size_t(mBlockCounts[0]), std::vector<uint8_t>());
    mLazy.reset();
    const size_t nanchor = keys.size();
    const int32_t cap = rootSize;
    // The knots of any anchor from a few leaf lookups (the locator): no anchor list, supports
    // or per-root anchor lists of the lattice are needed, only its octree and anchor keys.

    // Per anchor, once: its spacing, and whether its knots are uniform at that spacing away
    // from the faces (most anchors), when its function is the single basis function centred
    // on its position at that spacing and its support is that position +- 2 spacings. The
    // others keep their knots, as their 12 knot steps packed in 8 bytes (packed::pack);
    // their coefficients at that spacing (alpha per axis) come from the alpha cache when a
    // block sums them.
    tbb::enumerable_thread_specific<Scratch> scratch;
    src.spec.assign(nanchor, 0);
    const size_t ngroup = (nanchor + 63) / 64;
    src.otherBits.assign(ngroup, 0);
    src.otherBase.assign(ngroup + 1, 0);
    constexpr size_t kRange = 65536; // fixed ranges, whole groups: the same for any thread count
    const size_t nrange = (nanchor + kRange - 1) / kRange;
    struct RangeOthers {
        std::vector<uint64_t> words; ///< packed, or kWide | index in wide
        std::vector<Other> wide;
    };
    std::vector<RangeOthers> rangeOthers(nrange);
    // The knots come from the face masks of the leaves' lines (a few word operations per
    // anchor) unless those would outweigh the model (a large, mostly coarse domain): then
    // from walks through the leaves, shared along lattice lines (LineKnots).
    std::unique_ptr<lattice::FaceMasks> masks;
    if (!locator.needsLattice() && lattice::FaceMasks::bytesFor(dom) <= std::max(size_t(64) << 20, 8 * nanchor))
        masks.reset(new lattice::FaceMasks(locator, threaded));
    tbb::enumerable_thread_specific<LineKnots> lineKnots;
    util::forRange(nrange, threaded, 1, [&](size_t b, size_t e) {
        LineKnots& lines = lineKnots.local();
        for (size_t r = b; r < e; ++r) {
            if (!masks) lines.start(locator, dom, uint32_t(r));
            for (size_t a = r * kRange; a < std::min(nanchor, (r + 1) * kRange); ++a) {
                // The anchor's position and phantom code from its key, its knots relative to
                // the origin.
                int32_t rel[3];
                relativePosition(keys[a], rel);
                const uint32_t code = uint32_t(keys[a] & 31);
                const std::array<int8_t, 3> ph{{int8_t(int(code % 3) - 1), int8_t(int((code / 3) % 3) - 1),
                                                int8_t(int(code / 9) - 1)}};
                std::array<lattice::IntKnots, 3> kn;
                int32_t common = 0;
                if (masks) {
                    masks->knots(rel, ph, kn);
                    for (int ax = 0; ax < 3; ++ax)
                        for (int32_t t : kn[size_t(ax)]) common |= t;
                } else {
                    const lattice::Coord pos(mOrigin[0] + rel[0], mOrigin[1] + rel[1], mOrigin[2] + rel[2]);
                    if (code == 13) lines.knots(pos, kn); // a real anchor (no phantom component)
                    else locator.knots(pos, ph, kn);
                    for (int ax = 0; ax < 3; ++ax)
                        for (int32_t& t : kn[size_t(ax)]) common |= (t -= mOrigin[ax]);
                }
                // The largest power of two (at most the root size) dividing every knot: the
                // spacing of the coarsest uniform basis holding the function.
                int32_t sp = cap;
                while (sp > 1 && (common & (sp - 1)) != 0) sp >>= 1;
                int32_t shift = 0;
                while ((1 << shift) < sp) ++shift;
                bool uniform = true;
                for (int ax = 0; ax < 3 && uniform; ++ax) {
                    const auto& k = kn[size_t(ax)];
                    uniform = k[1] - k[0] == sp && k[2] - k[1] == sp && k[3] - k[2] == sp && k[4] - k[3] == sp &&
                              k[0] >= 0 && k[4] <= mSize[size_t(ax)];
                }
                src.spec[a] = uint8_t(shift | (uniform ? kUniform : 0));
                if (uniform) continue;
                src.otherBits[a >> 6] |= uint64_t(1) << (a & 63);
                Other ot;
                for (int ax = 0; ax < 3; ++ax) {
                    const auto& k = kn[size_t(ax)];
                    const int32_t d[4] = {rel[ax] - k[0], rel[ax] - k[1], k[3] - rel[ax], k[4] - rel[ax]};
                    if (k[2] != rel[ax] || d[0] < d[1] || d[1] < 0 || d[2] < 0 || d[3] < d[2] || d[3] > 65535 || d[0] > 65535)
                        throw ValueError("BrickField: an anchor's knots do not bracket its position");
                    for (int q = 0; q < 4; ++q) ot.d[ax][q] = uint16_t(d[q]);
                }
                uint64_t word;
                if (!packed::pack(ot, word)) {
                    word = packed::kWide | uint64_t(rangeOthers[r].wide.size());
                    rangeOthers[r].wide.push_back(ot);
                }
                rangeOthers[r].words.push_back(word);
            }
        }
    });
    masks.reset(); // every knot is known: the masks go before the lists are built
    std::vector<size_t> otherAt(nrange + 1, 0), wideAt(nrange + 1, 0);
    for (size_t r = 0; r < nrange; ++r) {
        otherAt[r + 1] = otherAt[r] + rangeOthers[r].words.size();
        wideAt[r + 1] = wideAt[r] + rangeOthers[r].wide.size();
    }
    if (otherAt[nrange] > size_t(std::numeric_limits<uint32_t>::max()))
        throw ValueError("BrickField: too many anchors of irregular knots");
    src.others.resize(otherAt[nrange]);
    src.wide.resize(wideAt[nrange]);
    util::forRange(nrange, threaded, 1, [&](size_t b, size_t e) {
        for (size_t r = b; r < e; ++r) {
            RangeOthers& ro = rangeOthers[r];
            uint64_t* out = src.others.data() + otherAt[r];
            for (size_t i = 0; i < ro.words.size(); ++i)
                out[i] = (ro.words[i] & packed::kWide) ? ro.words[i] + wideAt[r] : ro.words[i];
            std::copy(ro.wide.begin(), ro.wide.end(), src.wide.begin() + ptrdiff_t(wideAt[r]));
            std::vector<uint64_t>().swap(ro.words);
            std::vector<Other>().swap(ro.wide);
            uint32_t at = uint32_t(otherAt[r]);
            for (size_t g = r * (kRange / 64); g < std::min(ngroup, (r + 1) * (kRange / 64)); ++g) {
                src.otherBase[g] = at;
                at += uint32_t(__builtin_popcountll(src.otherBits[g]));
            }
        }
    });

    // The blocks slab by slab along x: a slab's anchors (those whose support meets it) lie
    // within two root sizes of it, a contiguous range of the x-major keys, and are assigned to
    // its blocks in ascending order; a block then sums its list as it is. A lazy field keeps
    // the lists of the blocks that are not constant instead (their anchors' values differ).
    const size_t nbx = size_t(mBlockCounts[0]), nby = size_t(mBlockCounts[1]), nbz = size_t(mBlockCounts[2]);
    if (lz) {
        lz->lists.assign(nbx, std::vector<uint8_t>());
        lz->listAt.assign(nb, 0);
        lz->listCount.assign(nb, 0);
        lz->hull.assign(nb * 2 * size_t(channels), 0.0f);
    }
    struct SlabLists {
        std::vector<std::vector<uint32_t>> lists;
        std::vector<size_t> offsets;
        std::vector<double> lo, hi; ///< a lazy field's: per block and channel, its anchors' value range
    };
    tbb::enumerable_thread_specific<SlabLists> slabLists;
    util::forRange(nbx, threaded, 1, [&](size_t sb, size_t se) {
        Scratch& sc = scratch.local();
        std::vector<std::vector<uint32_t>>& lists = slabLists.local().lists;
        lists.resize(nby * nbz);
        std::vector<size_t>& offsets = slabLists.local().offsets;
        std::vector<double>& vlo = slabLists.local().lo;
        std::vector<double>& vhi = slabLists.local().hi;
        const size_t nch = size_t(channels);
        for (size_t bx = sb; bx < se; ++bx) {
            for (auto& l : lists) l.clear();
            offsets.assign(nby * nbz, npos);
            // A lazy field's blocks learn their anchors' value ranges as the anchors are
            // assigned, in key order (the values read in sequence, not per block at random).
            if (lz) {
                vlo.assign(nby * nbz * nch, std::numeric_limits<double>::infinity());
                vhi.assign(nby * nbz * nch, -std::numeric_limits<double>::infinity());
            }
            std::vector<uint8_t>& store = mStore[bx];
            const int32_t X0 = int32_t(8 * bx), X1 = std::min(X0 + 8, mSize[0]);
            // Supports reach at most 2 root sizes from their anchor (two knot steps).
            const int64_t xlo = std::max<int64_t>(0, int64_t(X0) - 2 * cap + 1);
            const int64_t xhi = std::min<int64_t>(mSize[0], int64_t(X1) + 2 * cap - 1);
            const auto first = std::lower_bound(keys.begin(), keys.end(), uint64_t(xlo) << (2 * kKeyBits + 5));
            const auto last = std::lower_bound(first, keys.end(), uint64_t(xhi + 1) << (2 * kKeyBits + 5));
            for (size_t a = size_t(first - keys.begin()); a < size_t(last - keys.begin()); ++a) {
                int32_t lo[3], hi[3];
                src.supportOf(a, lo, hi);
                if (!(lo[0] < X1 && X0 < hi[0])) continue;
                const int32_t by0 = std::max(lo[1], 0) >> 3, by1 = std::min((hi[1] - 1) >> 3, int32_t(nby) - 1);
                const int32_t bz0 = std::max(lo[2], 0) >> 3, bz1 = std::min((hi[2] - 1) >> 3, int32_t(nbz) - 1);
                if (lz) {
                    double v[kMaxChannels];
                    for (size_t c = 0; c < nch; ++c) v[c] = src.value(a, int(c));
                    for (int32_t bz = bz0; bz <= bz1; ++bz)
                        for (int32_t by = by0; by <= by1; ++by) {
                            const size_t k = size_t(bz) * nby + size_t(by);
                            lists[k].push_back(uint32_t(a));
                            for (size_t c = 0; c < nch; ++c) {
                                vlo[k * nch + c] = std::min(vlo[k * nch + c], v[c]);
                                vhi[k * nch + c] = std::max(vhi[k * nch + c], v[c]);
                            }
                        }
                    continue;
                }
                for (int32_t bz = bz0; bz <= bz1; ++bz)
                    for (int32_t by = by0; by <= by1; ++by) lists[size_t(bz) * nby + size_t(by)].push_back(uint32_t(a));
            }
            for (size_t bz = 0; bz < nbz; ++bz)
                for (size_t by = 0; by < nby; ++by) {
                    const size_t bi = (bz * nby + by) * nbx + bx;
                    std::vector<uint32_t>& list = lists[bz * nby + by];
                    if (lz) {
                        Block& blk = mBlocks[bi];
                        if (list.empty()) {
                            blk.flags = kConstant;
                            continue;
                        }
                        // Every anchor of the same value: the field is that value (Sources::sameValues).
                        const double* lo = vlo.data() + (bz * nby + by) * nch;
                        const double* hi = vhi.data() + (bz * nby + by) * nch;
                        bool same = true;
                        for (size_t c = 0; c < nch; ++c) same = same && lo[c] == hi[c];
                        if (same) {
                            blk.flags = kConstant;
                            for (size_t c = 0; c < nch; ++c) blk.value[c] = float(lo[c]);
                            continue;
                        }
                        blk.flags = kLazy;
                        std::vector<uint8_t>& out = lz->lists[bx];
                        lz->listAt[bi] = out.size();
                        lz->listCount[bi] = uint32_t(list.size());
                        uint32_t prev = 0;
                        for (uint32_t a : list) {
                            io::detail::appendVarint(out, a - prev);
                            prev = a;
                        }
                        // The range of the anchors' values, rounded outward to float.
                        float* h = lz->hull.data() + bi * 2 * size_t(channels);
                        for (int c = 0; c < channels; ++c) {
                            const double mn = lo[c], mx = hi[c];
                            float fmn = float(mn), fmx = float(mx);
                            if (double(fmn) > mn) fmn = std::nextafter(fmn, -std::numeric_limits<float>::infinity());
                            if (double(fmx) < mx) fmx = std::nextafter(fmx, std::numeric_limits<float>::infinity());
                            h[c] = fmn;
                            h[channels + c] = fmx;
                        }
                        continue;
                    }
                    lattice::IntBox box = blockBox(bi);
                    sc.list.swap(list);
                    offsets[bz * nby + by] = src.sum(*this, box, sc, mBlocks[bi], store);
                    sc.list.swap(list);
                }
            // The slab's bricks are all written: no more reallocation, point the blocks there.
            store.shrink_to_fit();
            if (lz) lz->lists[bx].shrink_to_fit();
            for (size_t i = 0; i < nby * nbz; ++i)
                if (offsets[i] != npos) mBlocks[i * nbx + bx].coeffs = store.data() + offsets[i];
        }
    });

    mCoefficients = mBrickCount = mRationalCount = mQuantisedCount = 0;
    for (const Block& b : mBlocks) {
        if (b.flags & kLazy) ++(lz->pending);
        if (!b.coeffs) continue;
        ++mBrickCount;
        mCoefficients += size_t(b.dims[0]) * b.dims[1] * b.dims[2] * size_t(channels + ((b.flags & kRational) ? 1 : 0));
        if (b.flags & kRational) ++mRationalCount;
        if (b.flags & kQuantised) ++mQuantisedCount;
    }
    mQuantError.fill(0.0);
    for (const Scratch& sc : scratch)
        for (int c = 0; c < channels; ++c) mQuantError[size_t(c)] = std::max(mQuantError[size_t(c)], sc.quantError[c]);
    if (lz) {
        lz->built.reset(new std::atomic<const Lazy::Built*>[nb]);
        for (size_t i = 0; i < nb; ++i) lz->built[i].store(nullptr, std::memory_order_relaxed);
        lz->owned.reset(new std::unique_ptr<Lazy::Built>[nb]);
        mLazy = std::move(lz);
    }
}

lattice::IntBox BrickField::blockBox(size_t bi) const
{
    const size_t nbx = size_t(mBlockCounts[0]), nby = size_t(mBlockCounts[1]);
    const int32_t bc[3] = {int32_t(bi % nbx), int32_t((bi / nbx) % nby), int32_t(bi / (nbx * nby))};
    lattice::IntBox box;
    for (int a = 0; a < 3; ++a) {
        box.lo[a] = mOrigin[a] + 8 * bc[a];
        box.hi[a] = mOrigin[a] + std::min(8 * bc[a] + 8, mSize[size_t(a)]);
    }
    return box;
}

const BrickField::Block& BrickField::lazyBlock(size_t bi) const
{
    Lazy& lz = *mLazy;
    const Lazy::Built* b = lz.built[bi].load(std::memory_order_acquire);
    if (b) return b->block;
    std::lock_guard<std::mutex> lock(lz.locks[bi % lz.locks.size()]);
    b = lz.built[bi].load(std::memory_order_relaxed);
    if (b) return b->block;
    std::unique_ptr<Lazy::Built> nb(new Lazy::Built);
    Scratch& sc = lz.scratch.local();
    // The block's anchor list from its deltas.
    sc.list.resize(lz.listCount[bi]);
    const std::vector<uint8_t>& bytes = lz.lists[bi % size_t(mBlockCounts[0])];
    const uint8_t* p = bytes.data() + lz.listAt[bi];
    uint32_t a = 0;
    for (uint32_t& v : sc.list) {
        uint64_t d = 0;
        io::detail::readVarint(p, bytes.data() + bytes.size(), d); // written by the build: well formed
        v = (a += uint32_t(d));
    }
    const size_t at = lz.src.sum(*this, blockBox(bi), sc, nb->block, nb->data);
    nb->data.shrink_to_fit();
    if (at != npos) nb->block.coeffs = nb->data.data() + at;
    {
        std::lock_guard<std::mutex> stats(lz.statsMutex);
        ++lz.summed;
        lz.bytes += sizeof(Lazy::Built) + nb->data.capacity();
        const Block& k = nb->block;
        if (k.coeffs) {
            ++lz.bricks;
            lz.coefficients += size_t(k.dims[0]) * k.dims[1] * k.dims[2] * size_t(mChannels + ((k.flags & kRational) ? 1 : 0));
            if (k.flags & kRational) ++lz.rational;
            if (k.flags & kQuantised) ++lz.quantised;
        }
        for (int c = 0; c < mChannels; ++c) lz.quantError[size_t(c)] = std::max(lz.quantError[size_t(c)], sc.quantError[c]);
    }
    b = nb.get();
    lz.owned[bi] = std::move(nb);
    lz.built[bi].store(b, std::memory_order_release);
    return b->block;
}

void BrickField::buildAllBricks(bool threaded) const
{
    if (!mLazy) return;
    util::forRange(mBlocks.size(), threaded, 64, [&](size_t b, size_t e) {
        for (size_t i = b; i < e; ++i)
            if (mBlocks[i].flags & kLazy) lazyBlock(i);
    });
}

size_t BrickField::brickCount() const
{
    if (!mLazy) return mBrickCount;
    std::lock_guard<std::mutex> lock(mLazy->statsMutex);
    return mBrickCount + (mLazy->pending - mLazy->summed) + mLazy->bricks;
}

namespace {
/// An eager field's count, plus what a lazy field counts of the bricks it has summed (read
/// under its lock).
template <class L> size_t plusSummed(size_t eager, const std::unique_ptr<L>& lazy, size_t L::*count)
{
    if (!lazy) return eager;
    std::lock_guard<std::mutex> lock(lazy->statsMutex);
    return eager + (*lazy).*count;
}
} // namespace

size_t BrickField::builtBrickCount() const { return plusSummed(mBrickCount, mLazy, &Lazy::bricks); }
size_t BrickField::rationalBrickCount() const { return plusSummed(mRationalCount, mLazy, &Lazy::rational); }
size_t BrickField::coefficientCount() const { return plusSummed(mCoefficients, mLazy, &Lazy::coefficients); }
size_t BrickField::quantisedBrickCount() const { return plusSummed(mQuantisedCount, mLazy, &Lazy::quantised); }

double BrickField::quantisationError(int c) const
{
    if (c < 0 || c >= mChannels) return 0.0;
    if (!mLazy) return mQuantError[size_t(c)];
    std::lock_guard<std::mutex> lock(mLazy->statsMutex);
    return std::max(mQuantError[size_t(c)], mLazy->quantError[size_t(c)]);
}

size_t BrickField::memoryBytes() const
{
    size_t bytes = mBlocks.size() * sizeof(Block);
    for (const auto& s : mStore) bytes += s.capacity();
    if (mLazy) {
        bytes += mLazy->fixedBytes();
        std::lock_guard<std::mutex> lock(mLazy->statsMutex);
        bytes += mLazy->bytes;
    }
    return bytes;
}

/// 2^-shift for a block's knot spacing 2^shift (shift < 16, as the anchor records hold it).
constexpr double kInversePowers[16] = {1.0,         0.5,          0.25,          0.125,          0.0625,   0x1p-5,
                                       0x1p-6,      0x1p-7,       0x1p-8,        0x1p-9,         0x1p-10,  0x1p-11,
                                       0x1p-12,     0x1p-13,      0x1p-14,       0x1p-15};

template <int Order>
void BrickField::evalT(const double x[3], const Block& b, const int32_t vox[3], EvalResult& out) const
{
    const int32_t s = 1 << b.shift;
    const double inv = kInversePowers[b.shift]; // 1 / s, without a division
    float w[3][3][4];
    int32_t l[3];
    for (int a = 0; a < 3; ++a) {
        const int32_t intervals = mSize[size_t(a)] >> b.shift;
        const int32_t k = std::min(int32_t(x[a] * inv), intervals - 1); // x >= 0: truncation is the floor
        weights<Order>(x[a], k, s, mSize[size_t(a)], intervals, inv, w[a]);
        l[a] = k - ((vox[a] & ~7) >> b.shift); // brick index of coefficient k - 1
    }
    const size_t sy = b.dims[0], sz = size_t(b.dims[0]) * b.dims[1], vol = sz * b.dims[2];
    const size_t at = size_t(l[0]) + sy * size_t(l[1]) + sz * size_t(l[2]);
    bool rational = (b.flags & kRational) != 0;
    if (rational) { // a cell whose denominator is one (its bit after the coefficient sets)
        const size_t bytes = (b.flags & kQuantised) ? sizeof(int16_t) : sizeof(float);
        const uint8_t* mask = b.coeffs + vol * size_t(mChannels + 1) * bytes;
        const size_t cell = size_t(l[0]) + size_t(b.dims[0] - 3) * (size_t(l[1]) + size_t(b.dims[1] - 3) * size_t(l[2]));
        rational = !((mask[cell >> 3] >> (cell & 7)) & 1);
    }
    const int sets = mChannels + (rational ? 1 : 0);
    // The channels' numerators, then the denominator if the block stores one.
    double rr[kMaxChannels + 1][10];
    if (b.flags & kQuantised) {
        contractSets<Order, int16_t>(sets, b.coeffs + at * sizeof(int16_t), vol, sy, sz, w, rr);
        // c = lo + scale (q + 32767), and the weights sum to one (their derivatives to zero).
        for (int k = 0; k < sets; ++k) {
            const double sc = b.scale[k];
            rr[k][0] = double(b.lo[k]) + sc * (32767.0 + rr[k][0]);
            for (int d = 1; d < (Order == 0 ? 1 : Order == 1 ? 4 : 10); ++d) rr[k][d] *= sc;
        }
    } else {
        contractSets<Order, float>(sets, b.coeffs + at * sizeof(float), vol, sy, sz, w, rr);
    }
    for (int ch = 0; ch < mChannels; ++ch) storeQuotient<Order>(rr[ch], rational ? rr[mChannels] : nullptr, ch, out);
}

namespace {
/// The result of evaluating a constant block: its values, no derivatives. @return true.
inline bool constantResult(const float* value, int channels, EvalResult& out)
{
    out = EvalResult();
    for (int c = 0; c < channels; ++c) out.value[c] = value[c];
    return true;
}
} // namespace

inline const BrickField::Block* BrickField::blockOf(const Vec3d& p, double x[3], int32_t vox[3]) const
{
    for (int a = 0; a < 3; ++a) {
        x[a] = p[a] - mOrigin[a];
        if (!(x[a] >= 0.0 && x[a] <= double(mSize[size_t(a)]))) return nullptr;
        vox[a] = std::min(int32_t(x[a]), mSize[size_t(a)] - 1);
    }
    const size_t bi = blockAt(vox);
    return (mBlocks[bi].flags & kLazy) ? &lazyBlock(bi) : &mBlocks[bi];
}

bool BrickField::eval(const Vec3d& p, int order, EvalResult& out) const
{
    double x[3];
    int32_t vox[3];
    const Block* bp = blockOf(p, x, vox);
    if (!bp) return false;
    const Block& b = *bp;
    if (b.flags & kConstant) return constantResult(b.value, mChannels, out);
    if (order <= 0) evalT<0>(x, b, vox, out);
    else if (order == 1) evalT<1>(x, b, vox, out);
    else evalT<2>(x, b, vox, out);
    return true;
}

namespace {
/// Where index point @a x (relative to the origin, in the domain) lies in brick @a b: the
/// brick index of its cell's first function per axis, as evalT computes it.
inline void cellOf(const double x[3], const int32_t vox[3], int shift, const std::array<int32_t, 3>& size, int32_t l[3])
{
    for (int a = 0; a < 3; ++a) {
        const int32_t intervals = size[size_t(a)] >> shift;
        const int32_t k = std::min(int32_t(x[a] * kInversePowers[shift]), intervals - 1);
        l[a] = k - ((vox[a] & ~7) >> shift);
    }
}
} // namespace

__attribute__((always_inline)) inline double BrickField::cellBound(const Block& b, const double x[3], const int32_t vox[3], int c) const
{
    int32_t l[3];
    cellOf(x, vox, b.shift, mSize, l);
    const size_t c0 = size_t(b.dims[0] - 3), c1 = size_t(b.dims[1] - 3);
    const uint8_t* bounds = b.coeffs + b.boundsAt;
    float base, unit;
    std::memcpy(&base, bounds + size_t(c) * 8, 4);
    std::memcpy(&unit, bounds + size_t(c) * 8 + 4, 4);
    const size_t cells = c0 * c1 * size_t(b.dims[2] - 3);
    const size_t cell = size_t(l[0]) + c0 * (size_t(l[1]) + c1 * size_t(l[2]));
    return double(base) + double(unit) * bounds[size_t(mChannels) * 8 + size_t(c) * cells + cell];
}

bool BrickField::upperBound(const Vec3d& p, int c, double& ub) const
{
    double x[3];
    int32_t vox[3];
    const Block* bp = blockOf(p, x, vox);
    if (!bp) return false;
    const Block& b = *bp;
    if (b.flags & kConstant) {
        ub = b.value[c];
        return true;
    }
    if (!b.boundsAt) return false;
    ub = cellBound(b, x, vox, c);
    return true;
}

bool BrickField::evalBelow(const Vec3d& p, double below, EvalResult& out, bool& bounded) const
{
    double x[3];
    int32_t vox[3];
    const Block* bp = blockOf(p, x, vox);
    if (!bp) return false;
    const Block& b = *bp;
    bounded = false;
    if (b.flags & kConstant) return constantResult(b.value, mChannels, out);
    if (b.boundsAt) {
        const double ub = cellBound(b, x, vox, 0);
        if (ub < below) {
            bounded = true;
            out.value[0] = ub;
            return true;
        }
    }
    evalT<0>(x, b, vox, out);
    return true;
}

bool BrickField::valueBounds(const Vec3d& lo, const Vec3d& hi, double* vmin, double* vmax, Bounds mode) const
{
    double x0[3], x1[3];
    int32_t b0[3], b1[3];
    for (int a = 0; a < 3; ++a) {
        x0[a] = std::max(lo[a] - mOrigin[a], 0.0);
        x1[a] = std::min(hi[a] - mOrigin[a], double(mSize[size_t(a)]));
        if (!(x0[a] <= x1[a])) return false;
        b0[a] = std::min(int32_t(x0[a]), mSize[size_t(a)] - 1) >> 3;
        b1[a] = std::min(int32_t(x1[a]), mSize[size_t(a)] - 1) >> 3;
    }
    double mn[kMaxChannels], mx[kMaxChannels];
    std::fill(mn, mn + kMaxChannels, std::numeric_limits<double>::infinity());
    std::fill(mx, mx + kMaxChannels, -std::numeric_limits<double>::infinity());
    for (int32_t bz = b0[2]; bz <= b1[2]; ++bz)
        for (int32_t by = b0[1]; by <= b1[1]; ++by)
            for (int32_t bx = b0[0]; bx <= b1[0]; ++bx) {
                const int32_t vox[3] = {bx * 8, by * 8, bz * 8};
                const size_t bi = blockAt(vox);
                if ((mBlocks[bi].flags & kLazy) && mode == Bounds::Cheap) {
                    const float* h = mLazy->hull.data() + bi * 2 * size_t(mChannels);
                    for (int c = 0; c < mChannels; ++c) {
                        mn[c] = std::min(mn[c], double(h[c]));
                        mx[c] = std::max(mx[c], double(h[mChannels + c]));
                    }
                    continue;
                }
                const Block& b = (mBlocks[bi].flags & kLazy) ? lazyBlock(bi) : mBlocks[bi];
                if (b.flags & kConstant) {
                    for (int c = 0; c < mChannels; ++c) {
                        mn[c] = std::min(mn[c], double(b.value[c]));
                        mx[c] = std::max(mx[c], double(b.value[c]));
                    }
                    continue;
                }
                // The brick's functions non-zero on the part of the box inside the block.
                int32_t g0[3], g1[3];
                for (int a = 0; a < 3; ++a) {
                    const int32_t intervals = mSize[size_t(a)] >> b.shift;
                    const double inv = 1.0 / (1 << b.shift);
                    const int32_t base = vox[a] >> b.shift; // interval of the brick's index 1
                    const int32_t k0 = std::max(std::min(std::max(int32_t(std::floor(x0[a] * inv)), 0), intervals - 1), base);
                    const int32_t k1 = std::min(std::min(std::max(int32_t(std::floor(x1[a] * inv)), 0), intervals - 1),
                                                base + b.dims[a] - 4);
                    g0[a] = k0 - base;
                    g1[a] = k1 - base + 3;
                }
                const size_t sy = b.dims[0], sz = size_t(b.dims[0]) * b.dims[1], vol = sz * b.dims[2];
                const bool rational = (b.flags & kRational) != 0;
                for (int32_t z = g0[2]; z <= g1[2]; ++z)
                    for (int32_t y = g0[1]; y <= g1[1]; ++y)
                        for (int32_t x = g0[0]; x <= g1[0]; ++x) {
                            const size_t i = size_t(x) + sy * size_t(y) + sz * size_t(z);
                            double d = 1.0;
                            if (rational) {
                                d = coefficient(b, b.coeffs, vol, mChannels, i);
                                if (!(d > 0.0)) continue;
                            }
                            for (int ch = 0; ch < mChannels; ++ch) {
                                const double v = coefficient(b, b.coeffs, vol, ch, i) / d;
                                mn[ch] = std::min(mn[ch], v);
                                mx[ch] = std::max(mx[ch], v);
                            }
                        }
            }
    for (int ch = 0; ch < mChannels; ++ch) {
        vmin[ch] = mn[ch];
        vmax[ch] = mx[ch];
    }
    return true;
}

} // namespace model
} // namespace tsvdb
