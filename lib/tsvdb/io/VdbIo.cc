// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/VdbIo.h>
#include <tsvdb/io/TsFile.h>

#include <tsvdb/Exception.h>

#include <sys/stat.h>

#include <cerrno>
#include <cstring>

namespace tsvdb {
namespace io {

openvdb::GridPtrVec readVdbGrids(const std::string& path)
{
    openvdb::initialize();
    struct stat st;
    if (::stat(path.c_str(), &st) != 0) throw IoError(path + ": cannot open: " + std::strerror(errno));
    if (!S_ISREG(st.st_mode)) throw IoError(path + ": not a regular file");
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
