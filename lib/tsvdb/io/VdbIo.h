// SPDX-License-Identifier: Apache-2.0
/// @file VdbIo.h
/// @brief Reading OpenVDB files with errors that name the file and the grid.
#pragma once

#include <openvdb/openvdb.h>

#include <string>

namespace tsvdb {
namespace io {

/// Read every grid of a .vdb file. @throw IoError (missing/unreadable) or FormatError
/// (not a VDB file, truncated or corrupt), naming @a path.
openvdb::GridPtrVec readVdbGrids(const std::string& path);

/// The grid called @a name, or the first grid of @a type when @a name is empty.
/// @throw LookupError naming the file, the grid asked for and the grids it has.
openvdb::GridBase::Ptr findGrid(const openvdb::GridPtrVec& grids, const std::string& name,
                                const std::string& path);

/// Write @a grids to @a path through a temporary file renamed into place, with the file
/// metadata "creator" = @a creator when given. @throw IoError naming the file.
void writeVdbGrids(const std::string& path, const openvdb::GridCPtrVec& grids, const std::string& creator = "");

} // namespace io
} // namespace tsvdb
