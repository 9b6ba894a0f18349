// SPDX-License-Identifier: Apache-2.0
/// @file Varint.h
/// @brief LEB128 unsigned varints (7 bits per byte, low first) and the zig-zag map of signed
/// integers, shared by the .ts sections and the control-value streams.
#pragma once

#include <tsvdb/Exception.h>

#include <cstdint>
#include <string>
#include <vector>

namespace tsvdb {
namespace io {
namespace detail {

inline void appendVarint(std::vector<uint8_t>& out, uint64_t v)
{
    while (v >= 0x80) {
        out.push_back(uint8_t(v | 0x80));
        v >>= 7;
    }
    out.push_back(uint8_t(v));
}

/// Signed to unsigned so that small magnitudes of either sign give small varints.
inline uint64_t zigzag(int64_t v) { return (uint64_t(v) << 1) ^ uint64_t(v >> 63); }
inline int64_t unzigzag(uint64_t u) { return int64_t(u >> 1) ^ -int64_t(u & 1); }

enum class VarintStatus { Ok, Truncated, Overlong };

/// Read a varint from [p, end) into @a v, advancing @a p.
inline VarintStatus readVarint(const uint8_t*& p, const uint8_t* end, uint64_t& v)
{
    v = 0;
    for (int shift = 0; shift < 64; shift += 7) {
        if (p == end) return VarintStatus::Truncated;
        const uint8_t b = *p++;
        v |= uint64_t(b & 0x7f) << shift;
        if (!(b & 0x80)) return VarintStatus::Ok;
    }
    return VarintStatus::Overlong;
}

/// readVarint, or FormatError "WHERE: truncated WHAT" / "WHERE: overlong varint in WHAT".
inline uint64_t readVarintOrThrow(const uint8_t*& p, const uint8_t* end, const std::string& where, const char* what)
{
    uint64_t v = 0;
    const VarintStatus st = readVarint(p, end, v);
    if (st == VarintStatus::Truncated) throw FormatError(where + ": truncated " + what);
    if (st == VarintStatus::Overlong) throw FormatError(where + ": overlong varint in " + what);
    return v;
}

} // namespace detail
} // namespace io
} // namespace tsvdb
