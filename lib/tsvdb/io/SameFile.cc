// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/io/SameFile.h>

#include <tsvdb/Exception.h>

#include <sys/stat.h>

#include <filesystem>
#include <system_error>

namespace tsvdb {
namespace io {

namespace {

bool statOf(const std::string& p, struct stat& st) { return !p.empty() && ::stat(p.c_str(), &st) == 0; }

/// A path that does not exist yet, made absolute with its existing folders' links resolved.
std::string normalised(const std::string& p)
{
    std::error_code ec;
    const std::filesystem::path w = std::filesystem::weakly_canonical(std::filesystem::absolute(p, ec), ec);
    return ec ? std::filesystem::path(p).lexically_normal().string() : w.string();
}

} // namespace

bool sameExistingFile(const std::string& a, const std::string& b)
{
    struct stat sa, sb;
    return statOf(a, sa) && statOf(b, sb) && sa.st_dev == sb.st_dev && sa.st_ino == sb.st_ino;
}

void checkOutputsAreNotInputs(const std::vector<ToolFile>& inputs, const std::vector<ToolFile>& outputs)
{
    for (const ToolFile& out : outputs) {
        if (out.path.empty()) continue;
        for (const ToolFile& in : inputs) {
            if (in.path.empty()) continue;
            if (sameExistingFile(out.path, in.path))
                throw ValueError(out.role + " '" + out.path + "' is the same file as " + in.role + " '" + in.path +
                                 "'; refusing to write over an input");
        }
    }
    for (size_t i = 0; i < outputs.size(); ++i)
        for (size_t j = i + 1; j < outputs.size(); ++j) {
            const ToolFile &a = outputs[i], &b = outputs[j];
            if (a.path.empty() || b.path.empty()) continue;
            if (sameExistingFile(a.path, b.path) || normalised(a.path) == normalised(b.path))
                throw ValueError(a.role + " '" + a.path + "' and " + b.role + " '" + b.path +
                                 "' are the same file; give each output its own path");
        }
}

} // namespace io
} // namespace tsvdb
