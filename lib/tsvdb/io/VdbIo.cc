// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/io/TsFile.h>

#include <tsvdb/Exception.h>

#include <sys/stat.h>

#include <cerrno>
#include <cstdint>
#include <cstring>
#include <fstream>

namespace tsvdb {
namespace io {

namespace {

/// Walks what OpenVDB's File::open reads before any grid (the header, the file metadata and
/// the grid descriptors), checking every length and offset against the file's size.
/// OpenVDB reads these without testing the stream: past the end of a truncated file a string
/// length is an uninitialised integer, and it allocates and fills a string of that many bytes
/// (up to 4 GB each, seconds to minutes, or out of memory). A file this walk accepts holds
/// every byte that OpenVDB's walk reads, so its own reads see real data; what that data means
/// (grid types, compression, the trees) OpenVDB still checks itself.
class StructureCheck {
public:
    StructureCheck(const std::string& path, uint64_t size) : mPath(path), mSize(size), mIn(path, std::ios::binary)
    {
        if (!mIn) throw IoError(path + ": cannot open: " + std::strerror(errno));
    }

    void run()
    {
        if (mSize < 8) fail("it is shorter than a VDB header: the file is truncated or corrupt");
        const int64_t magic = i64();
        if (int32_t(magic & 0xFFFFFFFF) != openvdb::OPENVDB_MAGIC) return; // OpenVDB says "not a VDB file"
        const uint32_t version = u32();
        // Files older than OpenVDB 3 (format 222) lay out their header differently; OpenVDB
        // reads those on its own.
        if (version < openvdb::OPENVDB_FILE_VERSION_NODE_MASK_COMPRESSION) return;
        skip(4 + 4, "the header");               // library version
        const bool offsets = byte("the header") != 0;
        skip(36, "the header");                  // UUID
        const uint32_t metas = u32();            // file metadata: name, type, value bytes
        for (uint32_t i = 0; i < metas; ++i)
            for (int k = 0; k < 3; ++k) string("the file metadata");
        const int32_t grids = int32_t(u32());
        if (grids < 0) fail("its grid count is negative");
        if (!offsets) return; // a stream without grid offsets: read in order by OpenVDB
        for (int32_t g = 0; g < grids; ++g) {
            string("a grid descriptor"); // name
            string("a grid descriptor"); // type
            string("a grid descriptor"); // instance parent
            const int64_t gridPos = i64(), blockPos = i64(), endPos = i64();
            const int64_t here = int64_t(mAt);
            if (!(here <= gridPos && gridPos <= blockPos && blockPos <= endPos))
                fail("grid " + std::to_string(g + 1) + " has inconsistent offsets");
            if (uint64_t(endPos) > mSize)
                fail("grid " + std::to_string(g + 1) + " of " + std::to_string(grids) + " ends at byte " +
                     std::to_string(endPos) + ", past the end of the file (" + std::to_string(mSize) +
                     " bytes): the file is truncated or corrupt");
            // The grid's own metadata, read before its tree: its compression flags, then a
            // metadata map as the file's, inside the grid's bytes.
            seek(uint64_t(gridPos));
            mLimit = uint64_t(blockPos);
            skip(4, "a grid's metadata");
            const uint32_t gridMetas = u32("a grid's metadata");
            for (uint32_t i = 0; i < gridMetas; ++i)
                for (int k = 0; k < 3; ++k) string("a grid's metadata");
            mLimit = mSize;
            seek(uint64_t(endPos));
        }
    }

private:
    [[noreturn]] void fail(const std::string& why) const
    {
        throw FormatError(mPath + ": not a readable VDB file (" + why + ")");
    }
    void need(uint64_t n, const char* what)
    {
        if (n <= mLimit - mAt) return;
        if (mLimit < mSize) fail(std::string(what) + " runs past the grid's data: the file is corrupt");
        fail(std::string(what) + " runs past the end of the file (" + std::to_string(mSize) +
             " bytes): the file is truncated or corrupt");
    }
    void read(void* p, uint64_t n, const char* what)
    {
        need(n, what);
        if (!mIn.read(static_cast<char*>(p), std::streamsize(n))) fail("a read failed");
        mAt += n;
    }
    void seek(uint64_t to)
    {
        mIn.seekg(std::streamoff(to));
        mAt = to;
    }
    void skip(uint64_t n, const char* what)
    {
        need(n, what);
        seek(mAt + n);
    }
    uint32_t u32(const char* what = "the header")
    {
        uint32_t v;
        read(&v, 4, what);
        return v;
    }
    int64_t i64(const char* what = "a grid descriptor")
    {
        int64_t v;
        read(&v, 8, what);
        return v;
    }
    char byte(const char* what)
    {
        char c;
        read(&c, 1, what);
        return c;
    }
    /// A length-prefixed string (or metadata value): its length, then its bytes.
    void string(const char* what) { skip(u32(what), what); }

    std::string mPath;
    uint64_t mSize;
    uint64_t mLimit = mSize; ///< reads stop here: the file's end, or a grid's metadata's
    uint64_t mAt = 0;
    std::ifstream mIn;
};

} // namespace

openvdb::GridPtrVec readVdbGrids(const std::string& path)
{
    openvdb::initialize();
    struct stat st;
    if (::stat(path.c_str(), &st) != 0) throw IoError(path + ": cannot open: " + std::strerror(errno));
    if (!S_ISREG(st.st_mode)) throw IoError(path + ": not a regular file");
    StructureCheck(path, uint64_t(st.st_size)).run();
    openvdb::GridPtrVec grids;
    try {
        openvdb::io::File file(path);
        file.open(/*delayLoad=*/false);
        openvdb::GridPtrVecPtr all = file.getGrids();
        file.close();
        if (all) grids = *all;
    } catch (const openvdb::Exception& e) {
        throw FormatError(path + ": not a readable VDB file (" + e.what() + ")");
    } catch (const std::exception& e) {
        throw FormatError(path + ": not a readable VDB file (" + e.what() + ")");
    }
    return grids;
}

openvdb::GridBase::Ptr findGrid(const openvdb::GridPtrVec& grids, const std::string& name,
                                const std::string& path)
{
    for (const auto& g : grids)
        if (g && (name.empty() || g->getName() == name)) return g;
    std::string have;
    for (const auto& g : grids)
        if (g) have += (have.empty() ? "" : ", ") + g->getName() + " (" + g->valueType() + ")";
    throw LookupError(path + ": no grid '" + name + "' (the file has: " + (have.empty() ? "no grids" : have) + ")");
}

void writeVdbGrids(const std::string& path, const openvdb::GridCPtrVec& grids, const std::string& creator)
{
    writeAtomicVia(path, [&](const std::string& tmp) {
        try {
            openvdb::io::File f(tmp);
            openvdb::MetaMap meta;
            if (!creator.empty()) meta.insertMeta("creator", openvdb::StringMetadata(creator));
            f.write(grids, meta);
            f.close();
        } catch (const std::exception& e) {
            throw IoError(path + ": cannot write: " + e.what());
        }
    });
}

} // namespace io
} // namespace tsvdb
