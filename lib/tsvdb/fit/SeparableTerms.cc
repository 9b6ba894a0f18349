// SPDX-License-Identifier: Apache-2.0
/// @file SeparableTerms.cc
/// @brief The 1-D tables of SeparableTerms: distinct axis functions, their overlapping pairs
/// and the pairs' sums and moments.
#include <tsvdb/fit/SeparableTerms.h>

#include <tsvdb/math/BSpline.h>
#include <tsvdb/util/Parallel.h>

#include <tbb/parallel_sort.h>

#include <algorithm>

namespace tsvdb {
namespace fit {
namespace detail {

namespace {
/// Gauss-Legendre, 4 points on [0, 1]: exact for the degree-6 products of two cubic pieces.
const double kGaussX[4] = {0.0694318442029737, 0.3300094782075719, 0.6699905217924281, 0.9305681557970263};
const double kGaussW[4] = {0.1739274225687269, 0.3260725774312731, 0.3260725774312731, 0.1739274225687269};
} // namespace

SeparableTerms::Moments SeparableTerms::moments(const lattice::IntKnots& f, const lattice::IntKnots& g, int32_t lo,
                                                int32_t hi)
{
    Moments m;
    const int32_t L = std::max({f[0], g[0], lo}), R = std::min({f[4], g[4], hi});
    if (R <= L) return m;
    int32_t br[16];
    int nb = 0;
    br[nb++] = L;
    br[nb++] = R;
    for (int i = 0; i < 5; ++i) {
        if (f[size_t(i)] > L && f[size_t(i)] < R) br[nb++] = f[size_t(i)];
        if (g[size_t(i)] > L && g[size_t(i)] < R) br[nb++] = g[size_t(i)];
    }
    std::sort(br, br + nb);
    nb = int(std::unique(br, br + nb) - br);
    const math::KnotVector fd = lattice::toDouble(f), gd = lattice::toDouble(g);
    for (int p = 0; p + 1 < nb; ++p) {
        const double a = br[p], w = double(br[p + 1] - br[p]);
        for (int q = 0; q < 4; ++q) {
            const double u = a + w * kGaussX[q], wq = w * kGaussW[q];
            const math::BasisValue bf = math::evalCubicBasis(fd, u), bg = math::evalCubicBasis(gd, u);
            m.m0 += wq * bf.value * bg.value;
            m.m1 += wq * bf.d1 * bg.d1;
            m.m2 += wq * bf.d2 * bg.d2;
        }
    }
    // The sample positions of the elements in [L, R]: each element's lo..hi-1, and the
    // domain's upper face (evalCubicBasis takes spans half-open, and the left limit at t4).
    for (int32_t x = L; x < R || (x == R && R == hi); ++x)
        m.s += math::evalCubicBasis(fd, double(x)).value * math::evalCubicBasis(gd, double(x)).value;
    return m;
}

SeparableTerms::SeparableTerms(const lattice::TLattice& lat, bool threaded, const std::vector<uint32_t>* anchors)
{
    const size_t na = anchors ? anchors->size() : lat.anchorCount();
    const lattice::IntBox dom = lat.domain();
    mFunctionOf.resize(lat.anchorCount());
    for (int ax = 0; ax < 3; ++ax) {
        Axis& A = mAxis[ax];
        std::vector<std::pair<lattice::IntKnots, uint32_t>> all(na);
        util::forRange(na, threaded, 16384, [&](size_t b, size_t e) {
            for (size_t i = b; i < e; ++i) {
                const uint32_t a = anchors ? (*anchors)[i] : uint32_t(i);
                all[i] = {lat.anchors()[a].knots[ax], a};
            }
        });
        // Distinct knot vectors in ascending order: the same ids for any thread count.
        if (threaded) tbb::parallel_sort(all.begin(), all.end());
        else std::sort(all.begin(), all.end());
        A.functions.clear();
        for (size_t i = 0; i < na; ++i) {
            if (i == 0 || all[i].first != all[i - 1].first) A.functions.push_back(all[i].first);
            mFunctionOf[all[i].second][size_t(ax)] = uint32_t(A.functions.size() - 1);
        }
        std::vector<std::pair<lattice::IntKnots, uint32_t>>().swap(all);
        const size_t nf = A.functions.size();
        int32_t maxSpan = 0;
        for (const auto& k : A.functions) maxSpan = std::max(maxSpan, k[4] - k[0]);
        // Pairs whose supports overlap inside the domain: the partners g of f have
        // g[0] in (f[0] - maxSpan, f[4]), a window of the ascending list.
        auto forEachPartner = [&](size_t f, auto&& fn) {
            const lattice::IntKnots& kf = A.functions[f];
            const lattice::IntKnots from{{kf[0] - maxSpan, INT32_MIN, INT32_MIN, INT32_MIN, INT32_MIN}};
            for (auto it = std::lower_bound(A.functions.begin(), A.functions.end(), from);
                 it != A.functions.end() && (*it)[0] < kf[4]; ++it) {
                const int32_t L = std::max({kf[0], (*it)[0], dom.lo[ax]}), R = std::min({kf[4], (*it)[4], dom.hi[ax]});
                if (L < R) fn(size_t(it - A.functions.begin()));
            }
        };
        A.start.assign(nf + 1, 0);
        util::forRange(nf, threaded, 256, [&](size_t b, size_t e) {
            for (size_t f = b; f < e; ++f) {
                uint32_t n = 0;
                forEachPartner(f, [&](size_t) { ++n; });
                A.start[f + 1] = n;
            }
        });
        for (size_t f = 0; f < nf; ++f) A.start[f + 1] += A.start[f];
        A.partner.resize(A.start[nf]);
        A.value.resize(A.start[nf]);
        util::forRange(nf, threaded, 64, [&](size_t b, size_t e) {
            for (size_t f = b; f < e; ++f) {
                uint32_t p = A.start[f];
                forEachPartner(f, [&](size_t g) {
                    A.partner[p] = uint32_t(g);
                    A.value[p] = moments(A.functions[f], A.functions[g], dom.lo[ax], dom.hi[ax]);
                    ++p;
                });
            }
        });
    }
}

SeparableTerms::Row::Row(const SeparableTerms& terms) : mTerms(&terms)
{
    for (int ax = 0; ax < 3; ++ax) mSlot[ax].assign(terms.mAxis[ax].functions.size(), 0);
}

void SeparableTerms::Row::set(uint32_t a)
{
    for (int ax = 0; ax < 3; ++ax) {
        const Axis& A = mTerms->mAxis[ax];
        const uint32_t f = mTerms->mFunctionOf[a][size_t(ax)];
        for (uint32_t p = A.start[f]; p < A.start[f + 1]; ++p) mSlot[ax][A.partner[p]] = p;
    }
}

} // namespace detail
} // namespace fit
} // namespace tsvdb
