// SPDX-License-Identifier: Apache-2.0
/// @file LocalRefinement.cc
/// @brief Data-driven refinement before the first solve (refineByLocalFit): a cell is split
/// where the data are not locally smooth at its scale.
#include <tsvdb/fit/FitDetail.h>

#include <tsvdb/Exception.h>
#include <tsvdb/math/BSpline.h>

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>

namespace tsvdb {
namespace fit {

using namespace detail;

namespace {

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
/// the window fit of @a op. The window holds what the solve fits (Cursor::dataAt: the samples,
/// and a voxel mask's stand-ins). Other positions count as the background, the model's value
/// there, and the deviation is taken at them too; with a voxel mask, though, the model is free
/// at every position without a sample (the background by its masks whatever the spline does
/// there), so they take the nearest data along x, then y, then z (fillAlong) and only the
/// samples are judged: else the end of the data at a crop would look like a step and split
/// every cell along it down to the finest. Returns -1 when the cell holds no sample.
struct WindowScratch {
    std::vector<double> q, t1, t2, e1, e2;
    std::vector<uint8_t> judged; ///< per window position: the deviation counts there
    std::vector<uint8_t> have;   ///< per window position: it holds data (fillAlong)
    std::vector<int> near;
};

/// Fill the entries of q (m^3 per channel, x fastest) whose @a have flag is off, line by line
/// along axis @a axis, with the nearest filled entry of the line (the lower one on a tie);
/// lines with none stay empty.
void fillAlong(int axis, int m, int ch, size_t m3, std::vector<double>& q, std::vector<uint8_t>& have,
               std::vector<int>& near)
{
    const size_t stride = axis == 0 ? 1 : axis == 1 ? size_t(m) : size_t(m) * size_t(m);
    const size_t s1 = axis == 0 ? size_t(m) : 1, s2 = axis == 2 ? size_t(m) : size_t(m) * size_t(m);
    near.resize(size_t(m));
    for (int b = 0; b < m; ++b)
        for (int a = 0; a < m; ++a) {
            const size_t base = size_t(a) * s1 + size_t(b) * s2;
            int count = 0;
            for (int i = 0; i < m; ++i) count += have[base + size_t(i) * stride];
            if (count == 0 || count == m) continue;
            int last = -1; // the nearest filled index per position: a pass up, then a pass down
            for (int i = 0; i < m; ++i) {
                if (have[base + size_t(i) * stride]) last = i;
                near[size_t(i)] = last;
            }
            last = -1;
            for (int i = m - 1; i >= 0; --i) {
                if (have[base + size_t(i) * stride]) last = i;
                const int lower = near[size_t(i)];
                if (lower < 0 || (last >= 0 && last - i < i - lower)) near[size_t(i)] = last;
            }
            for (int i = 0; i < m; ++i) {
                const size_t at = base + size_t(i) * stride;
                if (have[at]) continue;
                const size_t from = base + size_t(near[size_t(i)]) * stride;
                for (int c = 0; c < ch; ++c) q[size_t(c) * m3 + at] = q[size_t(c) * m3 + from];
            }
            for (int i = 0; i < m; ++i) have[base + size_t(i) * stride] = 1;
        }
}

double windowResidual(const WindowOperator& op, const Coord& lo, SampleSource::Cursor& cur, int ch,
                      const std::vector<double>& background, bool voxelMask, WindowScratch& ws)
{
    std::vector<double>& q = ws.q;
    std::vector<double>& t1 = ws.t1;
    std::vector<double>& t2 = ws.t2;
    std::vector<double>& e1 = ws.e1;
    std::vector<double>& e2 = ws.e2;
    const int h = op.h, m = op.m, r = op.r;
    const size_t m3 = size_t(m) * size_t(m) * size_t(m);
    q.resize(m3 * size_t(ch));
    ws.judged.resize(m3);
    ws.have.resize(m3);
    double v[3];
    bool any = false, all = true;
    size_t idx = 0;
    for (int k = 0; k < m; ++k)
        for (int j = 0; j < m; ++j)
            for (int i = 0; i < m; ++i, ++idx) {
                const Coord ijk(lo[0] - r + i, lo[1] - r + j, lo[2] - r + k);
                const bool s = cur.at(ijk, v);
                const bool d = s || cur.dataAt(ijk, v);
                if (s && i >= r && i <= r + h && j >= r && j <= r + h && k >= r && k <= r + h) any = true;
                ws.judged[idx] = s || (!d && !voxelMask);
                ws.have[idx] = d;
                all = all && d;
                for (int c = 0; c < ch; ++c) q[size_t(c) * m3 + idx] = d ? v[c] : background[size_t(c)];
            }
    if (!any) return -1.0;
    if (voxelMask && !all)
        for (int axis = 0; axis < 3; ++axis) fillAlong(axis, m, ch, m3, q, ws.have, ws.near);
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
                    if (ws.judged[qi]) worst = std::max(worst, std::abs(Q[qi] - s));
                }
    }
    return worst;
}

} // namespace

size_t refineByLocalFit(TLattice& lat, const SampleSource& src, const std::vector<double>& background,
                        double absTolerance, int minCell, bool threaded)
{
    const int ch = src.channels();
    size_t splits = 0;
    // The 8^3 blocks that may hold samples (the source's regions): a cell that meets none
    // holds no sample and is not split, so its window (up to 25^3 reads at h = 8) is not
    // read. That matters for a material's fit, whose domain is the whole model's.
    openvdb::MaskTree sampled(false);
    for (const openvdb::CoordBBox& box : src.regions())
        sampled.sparseFill(openvdb::CoordBBox(Coord(box.min()[0] >> 3, box.min()[1] >> 3, box.min()[2] >> 3),
                                              Coord(box.max()[0] >> 3, box.max()[1] >> 3, box.max()[2] >> 3)),
                           true, true);
    // The cell's samples are those of its closed box [lo, lo + h] (windowResidual).
    auto mayHoldSamples = [&sampled](const Coord& lo, int h) {
        const openvdb::CoordBBox blocks(Coord(lo[0] >> 3, lo[1] >> 3, lo[2] >> 3),
                                        Coord((lo[0] + h) >> 3, (lo[1] + h) >> 3, (lo[2] + h) >> 3));
        openvdb::tree::ValueAccessor<const openvdb::MaskTree> acc(sampled);
        for (auto c = blocks.begin(); c; ++c)
            if (acc.isValueOn(*c)) return true;
        return false;
    };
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
            for (size_t i = b; i < e; ++i) {
                const Coord& lo = lat.nodes()[size_t(cand[i])].origin;
                split[i] = mayHoldSamples(lo, h) &&
                           windowResidual(op, lo, *cur, ch, background, src.hasVoxelMask(), ws) > absTolerance;
            }
        });
        for (size_t i = 0; i < cand.size(); ++i)
            if (split[i]) {
                lat.split(cand[i]);
                ++splits;
            }
    }
    return splits;
}

size_t widenFinestBands(TLattice& lat, const SampleSource& src, const std::vector<double>& background,
                        double absTolerance, int minCell, bool threaded)
{
    const int ch = src.channels();
    const int32_t h = 2 * std::max(minCell, 1);
    // Cells of edge 2 minCell with a finer neighbour (the finest cells touch none finer).
    std::vector<uint32_t> cand;
    for (size_t c = 0; c < lat.cellCount(); ++c) {
        const IntBox cb = lat.cellBox(c);
        if (cb.extent()[0] != h) continue;
        bool finer = false;
        for (int32_t o : lat.cellsOverlapping(IntBox{cb.lo - Coord(1), cb.hi + Coord(1)}))
            finer = finer || lat.cellBox(size_t(o)).extent()[0] < h;
        if (finer) cand.push_back(uint32_t(c));
    }
    const WindowOperator op(h, h);
    std::vector<uint8_t> split(cand.size(), 0);
    forRange(cand.size(), threaded, 8, [&](size_t b, size_t e) {
        auto cur = src.cursor();
        WindowScratch ws;
        for (size_t i = b; i < e; ++i)
            split[i] = absTolerance <= 0.0 ||
                       windowResidual(op, lat.cellBox(cand[i]).lo, *cur, ch, background, src.hasVoxelMask(), ws) >
                           absTolerance;
    });
    std::vector<int32_t> nodes;
    for (size_t i = 0; i < cand.size(); ++i)
        if (split[i]) nodes.push_back(lat.cellNode(cand[i]));
    for (int32_t nd : nodes) lat.split(nd);
    return nodes.size();
}

} // namespace fit
} // namespace tsvdb
