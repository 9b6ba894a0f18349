// SPDX-License-Identifier: Apache-2.0
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/io/ControlCoding.h>
#include <tsvdb/model/Attribute.h>

#include <gtest/gtest.h>

#include <cmath>
#include <random>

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
