// SPDX-License-Identifier: Apache-2.0
/// @file bench_sampler.cc
/// @brief ModelSampler's batched world-space sampling rate on one thread, the C++ side of
/// bench_python.sh (which times tsvdb.Model.sample on the same model and points).
///
/// usage: bench_sampler MODEL.ts POINTS.f64 [reps=5] [attribute=the first scalar]
/// POINTS.f64: raw little-endian doubles, x y z per point (world units). Prints one line per
/// extraction mode: "eager|lazy: median points/s".
#include <tsvdb/tsvdb.h>

#include <tbb/global_control.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <vector>

int main(int argc, char** argv)
{
    if (argc < 3) {
        std::fprintf(stderr, "usage: bench_sampler MODEL.ts POINTS.f64 [reps]\n");
        return 2;
    }
    const int reps = argc > 3 ? std::atoi(argv[3]) : 5;
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    openvdb::initialize();
    std::ifstream in(argv[2], std::ios::binary | std::ios::ate);
    const size_t bytes = size_t(in.tellg());
    std::vector<openvdb::Vec3d> p(bytes / sizeof(openvdb::Vec3d));
    in.seekg(0);
    in.read(reinterpret_cast<char*>(p.data()), std::streamsize(p.size() * sizeof(openvdb::Vec3d)));
    std::vector<double> out(p.size());
    for (auto mode : {tsvdb::model::Extraction::Eager, tsvdb::model::Extraction::Lazy}) {
        tsvdb::io::ReadOptions ro;
        ro.extraction = mode;
        const tsvdb::TSplineVolume m = tsvdb::read(argv[1], ro);
        size_t attr = 0;
        if (argc > 4) attr = m.attributeIndex(argv[4]);
        else
            while (attr + 1 < m.attributeCount() && m.attribute(attr).channels() != 1) ++attr;
        tsvdb::ModelSampler<double> s(m, attr);
        std::vector<double> rates;
        for (int r = 0; r <= reps; ++r) { // the first pass extracts lazily; not counted
            const auto t0 = std::chrono::steady_clock::now();
            s.wsSample(p.data(), p.size(), out.data());
            const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
            if (r > 0) rates.push_back(double(p.size()) / sec);
        }
        std::sort(rates.begin(), rates.end());
        std::printf("%s: %.4g points/s (checksum %.6g)\n", mode == tsvdb::model::Extraction::Eager ? "eager" : "lazy",
                    rates[rates.size() / 2], out[p.size() / 2]);
    }
    return 0;
}
