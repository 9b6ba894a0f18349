// SPDX-License-Identifier: Apache-2.0
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/io/ControlCoding.h>
#include <tsvdb/model/Attribute.h>

#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include <zstd.h>
#include <tsvdb/io/Varint.h>

using namespace tsvdb;
using namespace tsvdb::test;

namespace {

/// Integers like quantised control nets: smooth trends, rough parts, zeros (background), a few
/// large outliers that need escapes.
std::vector<int64_t> netLike(std::mt19937_64& rng, const TLattice& lat, int channels)
{
    std::normal_distribution<double> noise(0.0, 3.0);
    std::vector<int64_t> k(lat.anchorCount() * size_t(channels));
    for (size_t a = 0; a < lat.anchorCount(); ++a) {
        const Coord p = lat.anchors()[a].position;
        for (int c = 0; c < channels; ++c) {
            double v = 40.0 * std::sin(0.2 * p[0] + c) * std::cos(0.15 * p[1]) + 0.5 * p[2];
            if (p[0] < lat.origin()[0] + 4) v = 0.0; // empty space
            else if (rng() % 3 == 0) v += noise(rng);
            if (rng() % 200 == 0) v += (rng() % 2 ? 1.0 : -1.0) * double(rng() % 100000);
            k[a * size_t(channels) + size_t(c)] = int64_t(std::llround(v));
        }
    }
    return k;
}

} // namespace

TEST(TestControlCoding, DecodeGivesTheQuantisedValuesExactly)
{
    std::mt19937_64 rng(7);
    for (int trial = 0; trial < 6; ++trial) {
        const TLattice lat = randomLattice(rng, Coord(-8, 16, 0), 8, Coord(2, 1 + trial % 2, 2), 40 + 30 * trial);
        for (int channels : {1, 3}) {
            const std::vector<int64_t> k = netLike(rng, lat, channels);
            for (int config = 0; config < 4; ++config) {
                io::CodingOptions o;
                o.search = config == 3;
                o.predictor = config == 0 ? io::Predictor::None : io::Predictor::Parents;
                o.contexts = config == 2;
                io::CodingReport rep;
                const std::vector<uint8_t> bytes = io::encodeQuantised(lat, channels, k, o, &rep);
                EXPECT_EQ(rep.bytes, bytes.size());
                EXPECT_GT(rep.escapes, 0u); // the outliers exercise the escape stream
                const std::vector<int64_t> back = io::decodeQuantised(lat, channels, bytes.data(), bytes.size(), "m");
                ASSERT_EQ(back, k) << "trial " << trial << " channels " << channels << " config " << config;
                const std::vector<int64_t> serial =
                    io::decodeQuantised(lat, channels, bytes.data(), bytes.size(), "m", /*threaded=*/false);
                EXPECT_EQ(serial, k);
            }
        }
    }
}

TEST(TestControlCoding, SearchKeepsTheSmallestAndIsThreadIndependent)
{
    std::mt19937_64 rng(3);
    const TLattice lat = randomLattice(rng, Coord(0), 16, Coord(2, 2, 1), 300);
    const std::vector<int64_t> k = netLike(rng, lat, 1);
    size_t smallest = SIZE_MAX;
    for (int config = 0; config < 3; ++config) {
        io::CodingOptions o;
        o.search = false;
        o.predictor = config == 0 ? io::Predictor::None : io::Predictor::Parents;
        o.contexts = config == 1;
        smallest = std::min(smallest, io::encodeQuantised(lat, 1, k, o).size());
    }
    io::CodingOptions o;
    const std::vector<uint8_t> parallel = io::encodeQuantised(lat, 1, k, o);
    EXPECT_EQ(parallel.size(), smallest);
    o.threaded = false;
    EXPECT_EQ(io::encodeQuantised(lat, 1, k, o), parallel);
}

TEST(TestControlCoding, PredictionPaysOffOnSmoothNets)
{
    // A smooth net: parent-corner prediction leaves residuals near zero, so it must beat coding
    // the values themselves by a wide margin.
    std::mt19937_64 rng(11);
    const TLattice lat = randomLattice(rng, Coord(0), 16, Coord(2, 2, 2), 600);
    std::vector<int64_t> k(lat.anchorCount());
    for (size_t a = 0; a < k.size(); ++a) {
        const Coord p = lat.anchors()[a].position;
        k[a] = std::llround(500.0 * std::sin(0.1 * p[0]) * std::sin(0.07 * p[1] + 0.3) + 20.0 * p[2]);
    }
    io::CodingOptions o;
    o.search = false;
    o.predictor = io::Predictor::None;
    o.contexts = false;
    const size_t plain = io::encodeQuantised(lat, 1, k, o).size();
    o.predictor = io::Predictor::Parents;
    o.contexts = true;
    const size_t predicted = io::encodeQuantised(lat, 1, k, o).size();
    EXPECT_LT(2 * predicted, plain) << predicted << " vs " << plain;
}

TEST(TestControlCoding, MalformedStreamsAreFormatErrors)
{
    std::mt19937_64 rng(5);
    const TLattice lat = randomLattice(rng, Coord(0), 8, Coord(2, 1, 1), 60);
    const std::vector<int64_t> k = netLike(rng, lat, 3);
    const std::vector<uint8_t> bytes = io::encodeQuantised(lat, 3, k);
    for (size_t n = 0; n < bytes.size(); ++n)
        EXPECT_THROW(io::decodeQuantised(lat, 3, bytes.data(), n, "cut"), FormatError) << n;
    for (int trial = 0; trial < 3000; ++trial) {
        std::vector<uint8_t> b = bytes;
        b[rng() % b.size()] = uint8_t(rng());
        try {
            const auto v = io::decodeQuantised(lat, 3, b.data(), b.size(), "bad");
            EXPECT_EQ(v.size(), k.size());
        } catch (const FormatError&) {
        }
    }
    // the wrong lattice for the stream
    const TLattice other = randomLattice(rng, Coord(0), 8, Coord(2, 1, 1), 61);
    if (other.anchorCount() != lat.anchorCount())
        EXPECT_THROW(io::decodeQuantised(other, 3, bytes.data(), bytes.size(), "other"), FormatError);
}

TEST(TestControlCoding, QuantisedFieldStaysWithinHalfAStep)
{
    // The basis is a non-negative partition of unity (rational near T-junctions): moving each
    // control value by at most q/2 moves the field by at most q/2 everywhere.
    std::mt19937_64 rng(21);
    std::uniform_real_distribution<double> uni(-3.0, 5.0);
    for (int trial = 0; trial < 4; ++trial) {
        const TLattice lat = randomLattice(rng, Coord(4, -8, 0), 8, Coord(2, 2, 1), 50 + 40 * trial);
        const int channels = trial % 2 ? 3 : 1;
        const std::vector<double> bg(size_t(channels), 0.25);
        std::vector<double> v(lat.anchorCount() * size_t(channels));
        for (double& x : v) x = uni(rng);
        model::Attribute exact("a", channels == 3 ? model::AttributeType::Vec3 : model::AttributeType::Float, lat, bg,
                               v, model::Precision::Float64);
        model::Attribute coded = exact;
        const double step = 0.05 * (trial + 1);
        coded.quantise(step);
        EXPECT_EQ(coded.quantisationStep(), step);
        double worst = 0.0, worstValue = 0.0;
        for (size_t i = 0; i < v.size(); ++i) worstValue = std::max(worstValue, std::abs(coded.controlValues()[i] - v[i]));
        EXPECT_LE(worstValue, 0.5 * step * (1 + 1e-12));
        for (int s = 0; s < 3000; ++s) {
            const Vec3d p = randomPoint(rng, lat.domain());
            model::EvalResult a, b;
            ASSERT_TRUE(exact.field().eval(p, 0, a));
            ASSERT_TRUE(coded.field().eval(p, 0, b));
            for (int c = 0; c < channels; ++c) worst = std::max(worst, std::abs(a.value[c] - b.value[c]));
        }
        EXPECT_LE(worst, 0.5 * step * (1 + 1e-9)) << "trial " << trial;
        EXPECT_GT(worst, 0.05 * step); // the values did move
        // the integers give back the stored values, and the codec round-trips them
        const std::vector<int64_t> k = coded.quantisedValues();
        for (size_t i = 0; i < k.size(); ++i)
            EXPECT_EQ(coded.controlValues()[i], bg[i % size_t(channels)] + double(k[i]) * step);
        const std::vector<uint8_t> bytes = io::encodeQuantised(coded.lattice(), channels, k);
        EXPECT_EQ(io::decodeQuantised(coded.lattice(), channels, bytes.data(), bytes.size(), "m"), k);
        // new values drop the quantisation
        coded.setControlValues(v);
        EXPECT_EQ(coded.quantisationStep(), 0.0);
        EXPECT_THROW(coded.quantisedValues(), LookupError);
    }
}

TEST(TestControlCoding, FloatAttributesQuantiseConsistently)
{
    // In float precision the stored values are float(background + k step); the integers still
    // come back exactly, and a step too small for the values is refused.
    std::mt19937_64 rng(4);
    const TLattice lat = randomLattice(rng, Coord(0), 8, Coord(1, 1, 1), 20);
    std::vector<double> v(lat.anchorCount());
    for (double& x : v) x = std::uniform_real_distribution<double>(0, 100)(rng);
    model::Attribute a("a", model::AttributeType::Float, lat, {0.0}, v, model::Precision::Float32);
    a.quantise(0.37);
    const std::vector<int64_t> k = a.quantisedValues();
    for (size_t i = 0; i < k.size(); ++i) EXPECT_EQ(a.controlValues()[i], double(float(double(k[i]) * 0.37)));
    EXPECT_THROW(a.quantise(1e-300), ValueError);
    EXPECT_THROW(a.quantise(-1.0), ValueError);
    EXPECT_THROW(a.quantise(std::nan("")), ValueError);
}

namespace {

int64_t floorDivRef(int64_t a, int64_t b)
{
    int64_t q = a / b;
    if (a % b != 0 && ((a < 0) != (b < 0))) --q;
    return q;
}

/// The control value coding written plainly from its definition in ControlCoding.h and
/// TsFile.h (anchor levels, corner anchors found by lattice search, rounded means, contexts),
/// with prediction and contexts, packed as the format says: the coder must produce exactly
/// these bytes.
std::vector<uint8_t> referenceCoding(const TLattice& lat, int channels, const std::vector<int64_t>& k, int zstdLevel)
{
    int maxLevel = 0;
    while ((1 << (maxLevel + 1)) <= lat.rootSize()) ++maxLevel;
    const size_t n = lat.anchorCount(), ch = size_t(channels);
    std::vector<int> level(n);
    for (size_t i = 0; i < n; ++i) {
        const lattice::Anchor& a = lat.anchors()[i];
        if (a.isPhantom()) {
            level[i] = -1;
            continue;
        }
        int l = maxLevel;
        for (int ax = 0; ax < 3; ++ax) {
            const int32_t c = a.position[ax] - lat.origin()[ax];
            if (c) l = std::min(l, __builtin_ctz(uint32_t(c)));
        }
        level[i] = l;
    }
    std::vector<size_t> order;
    for (int l = maxLevel; l >= -1; --l)
        for (size_t i = 0; i < n; ++i)
            if (level[i] == l) order.push_back(i);
    std::vector<std::vector<uint8_t>> streams(16 * ch + 1);
    const lattice::IntBox dom = lat.domain();
    auto inside = [&](const Coord& q) {
        for (int ax = 0; ax < 3; ++ax)
            if (q[ax] < dom.lo[ax] || q[ax] > dom.hi[ax]) return false;
        return true;
    };
    for (size_t i : order) {
        const Coord p = lat.anchors()[i].position;
        std::vector<int64_t> corners;
        if (level[i] < 0) {
            corners.push_back(lat.findAnchor(p));
        } else if (level[i] == maxLevel) {
            for (int ax = 0; ax < 3 && corners.empty(); ++ax) {
                Coord q = p;
                q[ax] -= lat.rootSize();
                if (inside(q)) corners.push_back(lat.findAnchor(q));
            }
        } else {
            const int32_t h = 1 << level[i];
            std::vector<int> odd;
            for (int ax = 0; ax < 3; ++ax)
                if (((p[ax] - lat.origin()[ax]) / h) % 2) odd.push_back(ax);
            for (int c = 0; c < (1 << odd.size()); ++c) {
                Coord q = p;
                for (size_t b = 0; b < odd.size(); ++b) q[odd[b]] += ((c >> b) & 1) ? h : -h;
                corners.push_back(lat.findAnchor(q));
            }
        }
        for (int64_t j : corners) EXPECT_GE(j, 0) << "a corner anchor is missing";
        for (size_t c = 0; c < ch; ++c) {
            int64_t pred = 0, lo = 0, hi = 0;
            if (!corners.empty()) {
                int64_t sum = 0;
                lo = INT64_MAX;
                hi = INT64_MIN;
                for (int64_t j : corners) {
                    const int64_t v = k[size_t(j) * ch + c];
                    sum += v;
                    lo = std::min(lo, v);
                    hi = std::max(hi, v);
                }
                const int64_t cnt = int64_t(corners.size());
                pred = floorDivRef(2 * sum + cnt, 2 * cnt);
            }
            int bits = 0;
            for (uint64_t spread = uint64_t(hi - lo); spread; spread >>= 1) ++bits;
            const uint64_t z = io::detail::zigzag(k[i * ch + c] - pred);
            auto& s = streams[c * 16 + size_t(std::min(15, bits))];
            if (z < 255) {
                s.push_back(uint8_t(z));
            } else {
                s.push_back(255);
                io::detail::appendVarint(streams.back(), z - 255);
            }
        }
    }
    std::vector<uint8_t> out{uint8_t(io::Predictor::Parents), 1};
    for (const auto& s : streams) {
        io::detail::appendVarint(out, s.size());
        if (s.empty()) continue;
        std::vector<uint8_t> packed(ZSTD_compressBound(s.size()));
        packed.resize(ZSTD_compress(packed.data(), packed.size(), s.data(), s.size(), zstdLevel));
        io::detail::appendVarint(out, packed.size());
        out.insert(out.end(), packed.begin(), packed.end());
    }
    return out;
}

} // namespace

TEST(TestControlCoding, CodingMatchesAPlainImplementationOfTheFormat)
{
    std::mt19937_64 rng(21);
    for (int trial = 0; trial < 5; ++trial) {
        // root sizes 1 to 16, uneven root counts, refinement down to 1-voxel cells
        const int rootSize = 1 << (trial % 5);
        const TLattice lat =
            randomLattice(rng, Coord(-3, 5, 2 * trial), rootSize, Coord(3, 1 + trial % 3, 2), rootSize > 1 ? 60 : 0);
        for (int channels : {1, 3}) {
            const std::vector<int64_t> k = netLike(rng, lat, channels);
            io::CodingOptions o;
            o.search = false;
            o.predictor = io::Predictor::Parents;
            o.contexts = true;
            o.zstdLevel = 3;
            EXPECT_EQ(io::encodeQuantised(lat, channels, k, o), referenceCoding(lat, channels, k, 3))
                << "trial " << trial << " channels " << channels;
        }
    }
}

TEST(TestControlCoding, AHugeRootWithLittleRefinementDecodesWithoutDensePlanes)
{
    // One root of 2^16 voxels split only toward two opposite corners: the finest level's dense
    // y-z plane would hold 2^30 entries; the coder must not allocate it.
    TLattice lat(Coord(0), 1 << 16, Coord(1, 1, 1));
    for (const Coord target : {Coord(0), Coord((1 << 16) - 1)}) {
        for (int depth = 0; depth < 16; ++depth) {
            std::vector<int32_t> leaf;
            for (size_t nd = 0; nd < lat.nodes().size(); ++nd) {
                const lattice::Node& node = lat.nodes()[nd];
                if (!node.isLeaf() || node.size == 1) continue;
                const lattice::IntBox b = node.box();
                bool in = true;
                for (int ax = 0; ax < 3; ++ax) in = in && target[ax] >= b.lo[ax] && target[ax] < b.hi[ax];
                if (in) leaf.push_back(int32_t(nd));
            }
            for (int32_t nd : leaf) lat.split(nd);
        }
    }
    lat.balance();
    lat.build(false);
    std::mt19937_64 rng(5);
    const std::vector<int64_t> k = netLike(rng, lat, 1);
    const std::vector<uint8_t> bytes = io::encodeQuantised(lat, 1, k);
    EXPECT_EQ(io::decodeQuantised(lat, 1, bytes.data(), bytes.size(), "huge"), k);
}

TEST(TestControlCoding, ALargeLevelDecodesInParallelChunksToTheSameValues)
{
    // 1-voxel cells on a 48^3 domain: about 100k anchors on the finest level, which the decoder
    // splits into chunks decoded in parallel; the values must equal the serial decode's, and
    // truncated or corrupted streams must still be FormatErrors.
    TLattice lat(Coord(2, -4, 0), 8, Coord(6, 6, 6));
    lat.refineUniform(1);
    lat.build(false);
    std::mt19937_64 rng(11);
    for (int channels : {1, 3}) {
        const std::vector<int64_t> k = netLike(rng, lat, channels);
        const std::vector<uint8_t> bytes = io::encodeQuantised(lat, channels, k);
        io::CodingOptions serial;
        serial.threaded = false;
        EXPECT_EQ(io::encodeQuantised(lat, channels, k, serial), bytes); // the encoder's chunks too
        EXPECT_EQ(io::decodeQuantised(lat, channels, bytes.data(), bytes.size(), "big", /*threaded=*/true), k);
        EXPECT_EQ(io::decodeQuantised(lat, channels, bytes.data(), bytes.size(), "big", /*threaded=*/false), k);
        for (size_t cut : {bytes.size() / 3, bytes.size() - 1})
            EXPECT_THROW(io::decodeQuantised(lat, channels, bytes.data(), cut, "cut"), FormatError) << cut;
    }
}
