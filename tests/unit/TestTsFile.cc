// SPDX-License-Identifier: Apache-2.0
#include "TestUtil.h"

#include <tsvdb/Exception.h>
#include <tsvdb/io/TsFile.h>

#include <gtest/gtest.h>

#include <zlib.h>

#include <cstdio>
#include <cstring>
#include <filesystem>

using namespace tsvdb;
using namespace tsvdb::test;
namespace fs = std::filesystem;

namespace {

model::TSplineVolume sampleModel(int splits, uint64_t seed = 1, bool quantised = false)
{
    std::mt19937_64 rng(seed);
    TLattice lat = randomLattice(rng, Coord(-8, 0, 8), 8, Coord(2, 1, 1), splits);
    model::TSplineVolume m(lat.origin(), lat.rootSize(), lat.rootCounts());
    openvdb::math::Mat4d mat = openvdb::math::Mat4d::identity();
    mat.preScale(openvdb::math::Vec3d(0.1, 0.1, 0.2));
    mat.setTranslation(openvdb::math::Vec3d(1, 2, 3));
    m.setIndexToWorld(mat);
    m.activeBlocks().setActive(openvdb::Coord(-1, 0, 1));
    m.activeBlocks().setActive(openvdb::Coord(0, 0, 1));
    m.activeBlocks().setActive(openvdb::Coord(1, 0, 1));
    m.setActiveVoxelCount(1234);
    std::uniform_real_distribution<double> uni(0, 1);
    model::Attribute d("density", model::AttributeType::Float, lat, {0.0});
    std::vector<double> v(d.lattice().anchorCount());
    for (double& x : v) x = uni(rng);
    d.setControlValues(v);
    if (quantised) d.quantise(0.004);
    model::FitStats st;
    st.valid = true;
    st.sampleCount = 1000;
    st.valueMax = 1;
    st.maxError = 0.009;
    st.iterations.push_back({100, 0.05, 0.01, 0.5});
    st.iterations.push_back({300, 0.009, 0.001, 0.7});
    d.setFitStats(st);
    m.addAttribute(d);
    TLattice lat2 = randomLattice(rng, lat.origin(), 8, lat.rootCounts(), splits / 2);
    model::Attribute c("Cd", model::AttributeType::Vec3, lat2, {0.1, 0.2, 0.3}, model::Precision::Float64);
    std::vector<double> w(c.lattice().anchorCount() * 3);
    for (double& x : w) x = uni(rng);
    c.setControlValues(w);
    if (quantised) c.quantise(0.01);
    m.addAttribute(c);
    m.setMeta("command", "vdb2ts in.vdb out.ts --tolerance 0.01");
    return m;
}

void expectSameModel(const model::TSplineVolume& a, const model::TSplineVolume& b)
{
    ASSERT_EQ(a.attributeCount(), b.attributeCount());
    EXPECT_EQ(a.origin(), b.origin());
    EXPECT_EQ(a.indexToWorld(), b.indexToWorld());
    EXPECT_TRUE(a.activeBlocks() == b.activeBlocks());
    EXPECT_EQ(a.activeVoxelCount(), b.activeVoxelCount());
    EXPECT_EQ(a.metadata(), b.metadata());
    for (size_t i = 0; i < a.attributeCount(); ++i) {
        const auto& x = a.attribute(i);
        const auto& y = b.attribute(i);
        EXPECT_EQ(x.name(), y.name());
        EXPECT_EQ(x.type(), y.type());
        EXPECT_EQ(x.background(), y.background());
        EXPECT_EQ(x.controlValues(), y.controlValues()); // bit-exact doubles
        EXPECT_EQ(x.lattice().structureBits(), y.lattice().structureBits());
        EXPECT_TRUE(x.fitStats() == y.fitStats());
        EXPECT_EQ(x.quantisationStep(), y.quantisationStep());
    }
}

void patchCrcs(std::vector<uint8_t>& bytes)
{
    size_t pos = 12;
    while (pos + 12 <= bytes.size()) {
        uint64_t len = 0;
        for (int i = 0; i < 8; ++i) len |= uint64_t(bytes[pos + 4 + size_t(i)]) << (8 * i);
        if (pos + 16 > bytes.size() || len > bytes.size() - pos - 16) return;
        uLong crc = crc32(0L, Z_NULL, 0);
        crc = crc32(crc, bytes.data() + pos, uInt(12 + len));
        for (int i = 0; i < 4; ++i) bytes[pos + 12 + len + size_t(i)] = uint8_t(crc >> (8 * i));
        pos += 16 + len;
    }
}

} // namespace

TEST(TestTsFile, RoundTripIsBitExact)
{
    const model::TSplineVolume m = sampleModel(30);
    const auto bytes = io::serializeModel(m);
    const model::TSplineVolume r = io::deserializeModel(bytes.data(), bytes.size(), "mem");
    expectSameModel(m, r);
    EXPECT_EQ(io::serializeModel(r), bytes);
    // Evaluation is identical too.
    std::mt19937_64 rng(2);
    for (int i = 0; i < 500; ++i) {
        const auto p = randomPoint(rng, m.attribute(0).lattice().domain());
        model::EvalResult a, b;
        m.evalIndex(1, p, 1, a, false);
        r.evalIndex(1, p, 1, b, false);
        EXPECT_EQ(std::memcmp(&a, &b, sizeof(a)), 0);
    }
    // Read for lazy extraction: same model and file bytes, values to rounding (see
    // TestTSplineVolume.LazyExtraction...), and nothing extracted before the first evaluation.
    io::ReadOptions lazy;
    lazy.extraction = model::Extraction::Lazy;
    const model::TSplineVolume l = io::deserializeModel(bytes.data(), bytes.size(), "mem", lazy);
    expectSameModel(m, l);
    EXPECT_EQ(io::serializeModel(l), bytes);
    for (size_t i = 0; i < l.attributeCount(); ++i) {
        EXPECT_TRUE(l.attribute(i).field().isLazy());
        EXPECT_FALSE(l.attribute(i).lattice().hasElementAnchors());
        EXPECT_EQ(l.attribute(i).field().extractedElementCount(), 0u);
    }
    for (int i = 0; i < 500; ++i) {
        const auto p = randomPoint(rng, m.attribute(0).lattice().domain());
        model::EvalResult a, b;
        m.evalIndex(1, p, 1, a, false);
        l.evalIndex(1, p, 1, b, false);
        for (int c = 0; c < 3; ++c) EXPECT_NEAR(a.value[c], b.value[c], 1e-6);
    }
    EXPECT_GT(l.attribute(1).field().extractedElementCount(), 0u);
    // And through the file system.
    const fs::path dir = fs::temp_directory_path() / ("tsvdb_test_" + std::to_string(::getpid()));
    fs::create_directories(dir);
    const std::string path = (dir / "m.ts").string();
    io::writeModel(m, path);
    expectSameModel(m, io::readModel(path));
    size_t files = 0;
    for (const auto& e : fs::directory_iterator(dir)) { (void)e; ++files; }
    EXPECT_EQ(files, 1u) << "no temporary file may be left behind";
    fs::remove_all(dir);
}

TEST(TestTsFile, QuantisedRoundTripIsExactAndThreadIndependent)
{
    const model::TSplineVolume m = sampleModel(30, 2, /*quantised=*/true);
    const auto bytes = io::serializeModel(m);
    io::FileLayout layout;
    io::ReadOptions ro;
    ro.layout = &layout;
    const model::TSplineVolume r = io::deserializeModel(bytes.data(), bytes.size(), "mem", ro);
    expectSameModel(m, r);
    EXPECT_EQ(r.attribute(0).quantisedValues(), m.attribute(0).quantisedValues());
    EXPECT_EQ(io::serializeModel(r), bytes);
    io::WriteOptions serial;
    serial.threaded = false;
    EXPECT_EQ(io::serializeModel(m, serial), bytes);
    ASSERT_EQ(layout.attributes.size(), 2u);
    EXPECT_EQ(layout.attributes[0].coding, "quantised");
    EXPECT_EQ(layout.attributes[0].quantisationStep, 0.004);
    uint64_t total = 12;
    for (const auto& s : layout.sections) total += s.bytes;
    EXPECT_EQ(total, bytes.size());
    // the compact coding is smaller than the lossless one of the same values
    model::TSplineVolume lossless = sampleModel(30, 2, true);
    for (size_t i = 0; i < lossless.attributeCount(); ++i)
        lossless.attribute(i).setControlValues(lossless.attribute(i).controlValues());
    EXPECT_LT(bytes.size(), io::serializeModel(lossless).size());
    // version 1 cannot hold quantised values
    io::WriteOptions v1;
    v1.version = 1;
    EXPECT_THROW(io::serializeModel(m, v1), ValueError);
}

TEST(TestTsFile, BlockErrorsKeepEightSignificantBits)
{
    model::TSplineVolume m = sampleModel(10, 4);
    const std::vector<float> be = {0.0f, 1.234567e-4f, 0.0123f};
    ASSERT_EQ(m.activeBlocks().count(), be.size());
    m.attribute(0).setBlockErrors(be);
    const auto bytes = io::serializeModel(m);
    const model::TSplineVolume r = io::deserializeModel(bytes.data(), bytes.size(), "be.ts");
    ASSERT_EQ(r.attribute(0).blockErrors().size(), be.size());
    EXPECT_TRUE(r.attribute(1).blockErrors().empty());
    for (size_t i = 0; i < be.size(); ++i)
        EXPECT_NEAR(r.attribute(0).blockErrors()[i], be[i], be[i] / 256.0) << i;
    EXPECT_EQ(r.attribute(0).blockErrors()[0], 0.0f);
    io::WriteOptions v1;
    v1.version = 1;
    const auto old = io::serializeModel(m, v1);
    EXPECT_EQ(io::deserializeModel(old.data(), old.size(), "be1.ts").attribute(0).blockErrors(), be); // exact
}

TEST(TestTsFile, VersionOneFilesStillLoad)
{
    const model::TSplineVolume m = sampleModel(30, 3);
    io::WriteOptions v1;
    v1.version = 1;
    const auto old = io::serializeModel(m, v1);
    EXPECT_EQ(io::formatVersion(old.data(), old.size(), "old.ts"), 1u);
    const model::TSplineVolume r = io::deserializeModel(old.data(), old.size(), "old.ts");
    expectSameModel(m, r);
    EXPECT_EQ(io::serializeModel(r, v1), old);
    // and the same model in version 2 is smaller
    const auto now = io::serializeModel(r);
    EXPECT_EQ(io::formatVersion(now.data(), now.size(), "new.ts"), 3u); // the oldest that holds it
    EXPECT_LT(now.size(), old.size());
    for (size_t n = 0; n < old.size(); n += 61) EXPECT_THROW(io::deserializeModel(old.data(), n, "cut.ts"), FormatError);
}

TEST(TestTsFile, FloatPrecisionIsWhatTheFileHolds)
{
    model::TSplineVolume m = sampleModel(4);
    const double v = m.attribute(0).controlValues()[0];
    EXPECT_EQ(v, double(float(v)));
}

TEST(TestTsFile, EveryTruncationIsAFormatError)
{
    for (bool quantised : {false, true}) {
    const auto bytes = io::serializeModel(sampleModel(3, 1, quantised));
    ASSERT_LT(bytes.size(), 20000u);
    // The evaluation-only read (bricks, no octree: the leaf locator from the structure bits)
    // checks what the full read checks.
    io::ReadOptions lean;
    lean.extraction = model::Extraction::Bricks;
    lean.evaluationOnly = true;
    for (size_t n = 0; n < bytes.size(); ++n)
        for (const io::ReadOptions& ro : {io::ReadOptions(), lean}) {
            try {
                io::deserializeModel(bytes.data(), n, "cut.ts", ro);
                ADD_FAILURE() << "truncation at " << n << " was accepted";
            } catch (const FormatError& e) {
                EXPECT_EQ(std::string(e.what()).rfind("cut.ts", 0), 0u) << e.what();
            }
        }
    }
}

TEST(TestTsFile, RandomCorruptionNeverCrashes)
{
    for (bool quantised : {false, true}) {
    const auto bytes = io::serializeModel(sampleModel(3, 1, quantised));
    std::mt19937_64 rng(99);
    int accepted = 0, rejected = 0;
    for (int trial = 0; trial < 10000; ++trial) {
        std::vector<uint8_t> b = bytes;
        const int flips = 1 + int(rng() % 4);
        for (int f = 0; f < flips; ++f) b[rng() % b.size()] = uint8_t(rng());
        // Half the trials fix the checksums so that the semantic checks are exercised too.
        if (trial % 2) patchCrcs(b);
        // Half the trials read for evaluation only (the leaf locator from the bits).
        io::ReadOptions ro;
        if (trial % 4 >= 2) {
            ro.extraction = model::Extraction::Bricks;
            ro.evaluationOnly = true;
        }
        try {
            model::TSplineVolume m = io::deserializeModel(b.data(), b.size(), "bad.ts", ro);
            ++accepted; // a valid model: it must be usable
            model::EvalResult r;
            if (m.attributeCount()) m.evalIndex(0, Vec3d(0, 4, 12), 1, r, false);
        } catch (const FormatError&) {
            ++rejected;
        }
    }
    EXPECT_GT(rejected, 5000);
    std::printf("corruptions (%s): %d rejected, %d accepted as valid models\n", quantised ? "quantised" : "lossless",
                rejected, accepted);
    }
}

TEST(TestTsFile, BadMagicAndNewerVersion)
{
    auto bytes = io::serializeModel(sampleModel(2));
    auto b = bytes;
    b[1] = 'X';
    EXPECT_THROW(io::deserializeModel(b.data(), b.size(), "x.ts"), FormatError);
    b = bytes;
    b[8] = uint8_t(io::kFormatVersion + 1);
    try {
        io::deserializeModel(b.data(), b.size(), "new.ts");
        FAIL();
    } catch (const FormatError& e) {
        EXPECT_NE(std::string(e.what()).find("newer"), std::string::npos) << e.what();
    }
    b = bytes;
    b[b.size() - 20] ^= 1;
    try {
        io::deserializeModel(b.data(), b.size(), "crc.ts");
        FAIL();
    } catch (const FormatError& e) {
        EXPECT_NE(std::string(e.what()).find("checksum"), std::string::npos) << e.what();
    }
}

TEST(TestTsFile, IoErrorsNameTheFile)
{
    try {
        io::readModel("/nonexistent/dir/m.ts");
        FAIL();
    } catch (const IoError& e) {
        EXPECT_NE(std::string(e.what()).find("/nonexistent/dir/m.ts"), std::string::npos);
    }
    EXPECT_THROW(io::writeModel(sampleModel(1), "/nonexistent/dir/m.ts"), IoError);
    EXPECT_THROW(io::readModel("/"), IoError);
}
