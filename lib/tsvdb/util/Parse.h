// SPDX-License-Identifier: Apache-2.0
/// @file Parse.h
/// @brief Strict number parsing for option values and text formats: the whole string must be
/// one finite number, else ValueError naming what was being read.
#pragma once

#include <tsvdb/Exception.h>

#include <array>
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
    const bool parsed = used > 0;
    while (used < s.size() && std::isspace(static_cast<unsigned char>(s[used]))) ++used;
    if (!parsed || used != s.size() || !std::isfinite(v))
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

/// One number for all three (vdb_render's shorthand, e.g. `-absorb 0.1`) or exactly three
/// ("X,Y,Z"): two or four numbers are a mistake, not something to fill in silently.
/// @throw ValueError naming @a what and the count.
inline std::array<double, 3> parseTriple(const std::string& s, const std::string& what)
{
    const std::vector<double> v = parseNumbers(s, what);
    if (v.size() != 1 && v.size() != 3)
        throw ValueError(what + ": expected X,Y,Z (or one number for all three), got " + std::to_string(v.size()) +
                         " numbers in '" + s + "'");
    return v.size() == 1 ? std::array<double, 3>{v[0], v[0], v[0]} : std::array<double, 3>{v[0], v[1], v[2]};
}

/// Colours "R,G,B;R,G,B;...": at least one, each exactly three non-negative numbers.
/// @throw ValueError naming @a what.
inline std::vector<std::array<double, 3>> parseColours(const std::string& s, const std::string& what)
{
    std::vector<std::array<double, 3>> out;
    std::stringstream is(s);
    std::string item;
    while (std::getline(is, item, ';')) {
        const std::vector<double> c = parseNumbers(item, what);
        if (c.size() != 3 || c[0] < 0 || c[1] < 0 || c[2] < 0)
            throw ValueError(what + ": expected R,G,B;R,G,B;... (non-negative), got '" + item + "'");
        out.push_back({c[0], c[1], c[2]});
    }
    if (out.empty() || s.back() == ';') throw ValueError(what + ": expected R,G,B;R,G,B;..., got '" + s + "'");
    return out;
}

} // namespace util
} // namespace tsvdb
