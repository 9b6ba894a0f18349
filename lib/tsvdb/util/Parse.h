// SPDX-License-Identifier: Apache-2.0
/// @file Parse.h
/// @brief Strict number parsing for option values and text formats: the whole string must be
/// one finite number, else ValueError naming what was being read.
#pragma once

#include <tsvdb/Exception.h>

#include <cmath>
#include <sstream>
#include <string>
#include <vector>

namespace tsvdb {
namespace util {

/// @throw ValueError "WHAT: expected a number, got 'S'".
inline double parseNumber(const std::string& s, const std::string& what)
{
    size_t used = 0;
    double v = 0.0;
    try {
        v = std::stod(s, &used);
    } catch (const std::exception&) {
        used = 0;
    }
    while (used < s.size() && std::isspace(static_cast<unsigned char>(s[used]))) ++used;
    if (used == 0 || used != s.size() || !std::isfinite(v))
        throw ValueError(what + ": expected a number, got '" + s + "'");
    return v;
}

/// Numbers separated by @a sep ("1,2,3"); at least one. @throw ValueError.
inline std::vector<double> parseNumbers(const std::string& s, const std::string& what, char sep = ',')
{
    std::vector<double> out;
    std::stringstream is(s);
    std::string item;
    while (std::getline(is, item, sep)) out.push_back(parseNumber(item, what));
    if (out.empty() || (!s.empty() && s.back() == sep))
        throw ValueError(what + ": expected numbers separated by '" + std::string(1, sep) + "', got '" + s + "'");
    return out;
}

} // namespace util
} // namespace tsvdb
