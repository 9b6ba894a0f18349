// SPDX-License-Identifier: Apache-2.0
/// @file SameFile.h
/// @brief Refuse an output path that names an input file (or another output) before any work,
/// so that no tool ever writes its result over the data it reads.
///
/// Files are compared by device and inode, so hard links, symbolic links and spellings such as
/// `./a.vdb` or `dir/../a.vdb` are caught. Outputs that do not exist yet are compared with each
/// other by their absolute, lexically normalised paths (with symbolic links of the existing
/// folders resolved).
#pragma once

#include <string>
#include <vector>

namespace tsvdb {
namespace io {

/// A file a tool reads or writes, and what it is for ("input", "--error-grid", ...), so that the
/// message can name the option.
struct ToolFile {
    std::string role;
    std::string path;
};

/// Whether @a a and @a b name the same existing file (same device and inode).
bool sameExistingFile(const std::string& a, const std::string& b);

/// @throw ValueError "OUTPUT_ROLE 'OUT' is the same file as INPUT_ROLE 'IN'; refusing to write
/// over an input" if an output is an existing input file, or if two outputs name the same file.
/// Empty paths (options not given) are ignored.
void checkOutputsAreNotInputs(const std::vector<ToolFile>& inputs, const std::vector<ToolFile>& outputs);

} // namespace io
} // namespace tsvdb
