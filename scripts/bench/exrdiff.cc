// SPDX-License-Identifier: Apache-2.0
/// @file exrdiff.cc
/// @brief Compare two EXR images with the same display window over the pixels both hold (their
/// data windows' intersection): PSNR of RGB (peak 1, values clamped to [0, 1]) and of alpha,
/// max absolute difference. Used by the benchmarks and the tool tests.
///   exrdiff a.exr b.exr  ->  "psnr_rgb P psnr_alpha Q maxdiff M pixels N"
#include <tsvdb/render/ImageIo.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <exception>

int main(int argc, char** argv)
{
    if (argc != 3) {
        std::fprintf(stderr, "usage: exrdiff a.exr b.exr\n");
        return 2;
    }
    try {
        const auto a = tsvdb::render::readExr(argv[1]);
        const auto b = tsvdb::render::readExr(argv[2]);
        if (a.fullWidth != b.fullWidth || a.fullHeight != b.fullHeight) {
            std::fprintf(stderr, "exrdiff: display windows differ\n");
            return 1;
        }
        const int x0 = std::max(a.window.x0, b.window.x0), x1 = std::min(a.window.x1, b.window.x1);
        const int y0 = std::max(a.window.y0, b.window.y0), y1 = std::min(a.window.y1, b.window.y1);
        double se = 0, sa = 0, mx = 0;
        size_t n = 0;
        for (int y = y0; y <= y1; ++y)
            for (int x = x0; x <= x1; ++x, ++n) {
                const size_t ia = size_t(y - a.window.y0) * size_t(a.width()) + size_t(x - a.window.x0);
                const size_t ib = size_t(y - b.window.y0) * size_t(b.width()) + size_t(x - b.window.x0);
                for (int c = 0; c < 4; ++c) {
                    const double u = a.rgba[ia * 4 + size_t(c)], v = b.rgba[ib * 4 + size_t(c)];
                    const double d = std::clamp(u, 0.0, 1.0) - std::clamp(v, 0.0, 1.0);
                    (c < 3 ? se : sa) += d * d;
                    mx = std::max(mx, std::abs(u - v));
                }
            }
        if (n == 0) {
            std::fprintf(stderr, "exrdiff: the data windows do not overlap\n");
            return 1;
        }
        auto psnr = [](double mse) { return mse > 0 ? 10.0 * std::log10(1.0 / mse) : 999.0; };
        std::printf("psnr_rgb %.3f psnr_alpha %.3f maxdiff %.6g pixels %zu\n", psnr(se / (3.0 * double(n))),
                    psnr(sa / double(n)), mx, n);
    } catch (const std::exception& e) {
        std::fprintf(stderr, "exrdiff: %s\n", e.what());
        return 1;
    }
    return 0;
}
