// SPDX-License-Identifier: Apache-2.0
// Reading .vdb files: every truncation and a corrupt length are refused with a FormatError
// naming the file, deterministically and without OpenVDB's unchecked reads past the end.
#include <tsvdb/Exception.h>
#include <tsvdb/io/VdbIo.h>

#include <gtest/gtest.h>

#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

using namespace tsvdb;

namespace {

std::vector<char> fileBytes(const std::string& path)
{
    std::ifstream in(path, std::ios::binary);
    return std::vector<char>(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

void writeBytes(const std::string& path, const char* p, size_t n)
{
    std::ofstream out(path, std::ios::binary | std::ios::trunc);
    out.write(p, std::streamsize(n));
}

/// A small two-grid file with file and grid metadata.
std::string writeSample(const std::string& path)
{
    openvdb::initialize();
    auto a = openvdb::FloatGrid::create(0.0f);
    a->setName("density");
    a->insertMeta("note", openvdb::StringMetadata("a grid's own metadata"));
    auto acc = a->getAccessor();
    for (int i = 0; i < 20; ++i) acc.setValue(openvdb::Coord(i, 2 * i, 3 * i), float(i) * 0.5f);
    auto b = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
    b->setName("Cd");
    b->tree().setValue(openvdb::Coord(5, 5, 5), openvdb::Vec3s(1, 2, 3));
    io::writeVdbGrids(path, openvdb::GridCPtrVec{a, b}, "TestVdbIo");
    return path;
}

std::string tempPath(const char* name) { return ::testing::TempDir() + name; }

} // namespace

TEST(TestVdbIo, TheWholeFileReads)
{
    const std::string path = writeSample(tempPath("tsvdb_vdbio_whole.vdb"));
    const openvdb::GridPtrVec grids = io::readVdbGrids(path);
    ASSERT_EQ(grids.size(), 2u);
    auto a = openvdb::gridPtrCast<openvdb::FloatGrid>(io::findGrid(grids, "density", path));
    ASSERT_TRUE(a);
    EXPECT_EQ(a->tree().getValue(openvdb::Coord(7, 14, 21)), 3.5f);
    EXPECT_EQ(a->activeVoxelCount(), 20u);
    std::remove(path.c_str());
}

TEST(TestVdbIo, EveryTruncationIsRefusedNamingTheFile)
{
    const std::string path = writeSample(tempPath("tsvdb_vdbio_src.vdb"));
    const std::vector<char> bytes = fileBytes(path);
    ASSERT_GT(bytes.size(), 300u);
    const std::string cut = tempPath("tsvdb_vdbio_cut.vdb");
    size_t refused = 0;
    // Every length through the header, metadata and descriptors, then every 7th byte.
    for (size_t n = 0; n < bytes.size(); n += (n < 600 ? 1 : 7)) {
        writeBytes(cut, bytes.data(), n);
        try {
            io::readVdbGrids(cut);
            ADD_FAILURE() << "a file cut to " << n << " of " << bytes.size() << " bytes was read";
        } catch (const FormatError& e) {
            const std::string what = e.what();
            EXPECT_EQ(what.rfind(cut + ": ", 0), 0u) << what;
            EXPECT_NE(what.find("truncated"), std::string::npos) << n << " bytes: " << what;
            ++refused;
        }
    }
    EXPECT_GT(refused, 600u);
    std::remove(cut.c_str());
    std::remove(path.c_str());
}

TEST(TestVdbIo, AHugeMetadataLengthIsRefused)
{
    const std::string path = writeSample(tempPath("tsvdb_vdbio_len.vdb"));
    std::vector<char> bytes = fileBytes(path);
    // Header: magic 8, format 4, library 8, offsets flag 1, UUID 36; then the metadata count
    // and the first entry's name length.
    const size_t at = 8 + 4 + 8 + 1 + 36 + 4;
    uint32_t count;
    std::memcpy(&count, bytes.data() + at - 4, 4);
    ASSERT_EQ(count, 1u); // "creator"
    uint32_t len;
    std::memcpy(&len, bytes.data() + at, 4);
    ASSERT_EQ(len, 7u);
    const uint32_t huge = 0xF0000000u;
    std::memcpy(bytes.data() + at, &huge, 4);
    const std::string bad = tempPath("tsvdb_vdbio_bad.vdb");
    writeBytes(bad, bytes.data(), bytes.size());
    try {
        io::readVdbGrids(bad);
        ADD_FAILURE() << "a file with a 3.75 GB metadata name was read";
    } catch (const FormatError& e) {
        EXPECT_NE(std::string(e.what()).find("file metadata"), std::string::npos) << e.what();
    }
    std::remove(bad.c_str());
    std::remove(path.c_str());
}
