// SPDX-License-Identifier: Apache-2.0
/// @file Parallel.h
/// @brief The one loop helper behind every `bool threaded` parameter (OpenVDB style): TBB over
/// [0, n) in chunks, or the same chunks' body run serially.
#pragma once

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <cstddef>

namespace tsvdb {
namespace util {

/// Call f(begin, end) over sub-ranges covering [0, n), in parallel when @a threaded.
template <typename F> void forRange(size_t n, bool threaded, size_t grain, F&& f)
{
    if (threaded)
        tbb::parallel_for(tbb::blocked_range<size_t>(0, n, grain),
                          [&](const tbb::blocked_range<size_t>& r) { f(r.begin(), r.end()); });
    else
        f(size_t(0), n);
}

/// Call f(first, count) over consecutive chunks of at most @a Chunk items covering [0, n) (for
/// fixed-size stack buffers), the chunks spread over threads when @a threaded.
template <size_t Chunk, typename F> void forChunks(size_t n, bool threaded, F&& f)
{
    forRange(n, threaded, 4 * Chunk, [&](size_t b, size_t e) {
        for (size_t first = b; first < e; first += Chunk) f(first, e - first < Chunk ? e - first : Chunk);
    });
}

} // namespace util
} // namespace tsvdb
