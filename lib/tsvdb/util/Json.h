// SPDX-License-Identifier: Apache-2.0
/// @file Json.h
/// @brief String escaping for the JSON the tools write (tsinfo --json, vdb2ts --stats).
#pragma once

#include <iomanip>
#include <sstream>
#include <string>

namespace tsvdb {
namespace util {

/// @a s with quotes, backslashes and control characters escaped for a JSON string literal.
inline std::string jsonEscape(const std::string& s)
{
    std::ostringstream o;
    for (unsigned char c : s) {
        switch (c) {
        case '"': o << "\\\""; break;
        case '\\': o << "\\\\"; break;
        case '\n': o << "\\n"; break;
        case '\t': o << "\\t"; break;
        default:
            if (c < 0x20) o << "\\u" << std::hex << std::setw(4) << std::setfill('0') << int(c) << std::dec;
            else o << c;
        }
    }
    return o.str();
}

} // namespace util
} // namespace tsvdb
