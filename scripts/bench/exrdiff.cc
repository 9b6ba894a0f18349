// SPDX-License-Identifier: Apache-2.0
/// @file exrdiff.cc
/// @brief Compare two EXR images of the same size: PSNR of RGB (peak 1, values clamped to
/// [0, 1]) and of alpha, max absolute difference. Used by the benchmarks and the tool tests.
///   exrdiff a.exr b.exr  ->  "psnr_rgb P psnr_alpha Q maxdiff M"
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
        if (a.width() != b.width() || a.height() != b.height()) {
            std::fprintf(stderr, "exrdiff: sizes differ\n");
            return 1;
        }
        double se = 0, sa = 0, mx = 0;
        const size_t n = size_t(a.width()) * size_t(a.height());
        for (size_t i = 0; i < n; ++i) {
            for (int c = 0; c < 4; ++c) {
                const double x = std::clamp(double(a.rgba[i * 4 + c]), 0.0, 1.0);
                const double y = std::clamp(double(b.rgba[i * 4 + c]), 0.0, 1.0);
                const double d = x - y;
                (c < 3 ? se : sa) += d * d;
                mx = std::max(mx, std::abs(double(a.rgba[i * 4 + c]) - double(b.rgba[i * 4 + c])));
            }
        }
        auto psnr = [](double mse) { return mse > 0 ? 10.0 * std::log10(1.0 / mse) : 999.0; };
        std::printf("psnr_rgb %.3f psnr_alpha %.3f maxdiff %.6g\n", psnr(se / (3.0 * n)), psnr(sa / n), mx);
    } catch (const std::exception& e) {
        std::fprintf(stderr, "exrdiff: %s\n", e.what());
        return 1;
    }
    return 0;
}
