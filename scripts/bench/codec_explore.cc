// SPDX-License-Identifier: Apache-2.0
/// @file codec_explore.cc
/// @brief Bits per control point of each control-value coding option on the attributes of a
/// model, at quantisation steps given in % of the attribute's value range (round trip checked).
///   codec_explore model.ts 0.2 0.4 1
///   codec_explore model.ts --decode   (decode speed of the stored coding, median of 9, 1 and all threads)
#include <tsvdb/io/ControlCoding.h>
#include <tsvdb/io/TsFile.h>

#include <algorithm>
#include <chrono>
#include <cstring>
#include <cmath>
#include <cstdio>
#include <cstdlib>

using namespace tsvdb;

int main(int argc, char** argv)
{
    if (argc < 3) {
        std::fprintf(stderr, "usage: codec_explore model.ts STEP%%...\n");
        return 2;
    }
    io::ReadOptions ro;
    ro.extraction = model::Extraction::Lazy;
    const model::TSplineVolume m = io::readModel(argv[1], ro);
    if (std::strcmp(argv[2], "--decode") == 0) {
        for (size_t ai = 0; ai < m.attributeCount(); ++ai) {
            const model::Attribute& a = m.attribute(ai);
            const double step = a.quantisationStep();
            if (!(step > 0)) continue;
            std::vector<int64_t> k(a.controlValues().size());
            for (size_t i = 0; i < k.size(); ++i)
                k[i] = int64_t(std::nearbyint((a.controlValues()[i] - a.background()[i % size_t(a.channels())]) / step));
            const auto bytes = io::encodeQuantised(a.lattice(), a.channels(), k);
            for (int threaded = 0; threaded < 2; ++threaded) {
                std::vector<double> t;
                for (int rep = 0; rep < 9; ++rep) {
                    const auto t0 = std::chrono::steady_clock::now();
                    const auto back = io::decodeQuantised(a.lattice(), a.channels(), bytes.data(), bytes.size(), "x", threaded);
                    t.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
                    if (back != k) {
                        std::fprintf(stderr, "round trip failed\n");
                        return 1;
                    }
                }
                std::sort(t.begin(), t.end());
                std::printf("%-14s %9zu values %8zu bytes  %s  decode %.4f s (min %.4f)  %.1f M values/s (max %.1f)\n",
                            a.name().c_str(), k.size(), bytes.size(), threaded ? "threaded" : "1 thread", t[4], t[0],
                            double(k.size()) / 1e6 / t[4], double(k.size()) / 1e6 / t[0]);
            }
        }
        return 0;
    }
    for (size_t ai = 0; ai < m.attributeCount(); ++ai) {
        const model::Attribute& a = m.attribute(ai);
        const double range = a.fitStats().valueMax - a.fitStats().valueMin;
        const size_t n = a.lattice().anchorCount();
        for (int s = 2; s < argc; ++s) {
            const double step = std::atof(argv[s]) / 100.0 * range;
            std::vector<int64_t> k(a.controlValues().size());
            for (size_t i = 0; i < k.size(); ++i)
                k[i] = int64_t(std::nearbyint((a.controlValues()[i] - a.background()[i % size_t(a.channels())]) / step));
            struct Variant {
                const char* name;
                io::CodingOptions o;
            };
            std::vector<Variant> vs;
            for (int p = 0; p < 2; ++p)
                for (int c = 0; c < 2; ++c) {
                    io::CodingOptions o;
                    o.search = false;
                    o.predictor = io::Predictor(p);
                    o.contexts = c;
                    static const char* names[2][2] = {{"none", "none+ctx"}, {"parents", "parents+ctx"}};
                    vs.push_back({names[p][c], o});
                }
            vs.push_back({"search", io::CodingOptions()});
            for (const auto& v : vs) {
                io::CodingReport rep;
                const auto t0 = std::chrono::steady_clock::now();
                const auto bytes = io::encodeQuantised(a.lattice(), a.channels(), k, v.o, &rep);
                const auto t1 = std::chrono::steady_clock::now();
                const auto back = io::decodeQuantised(a.lattice(), a.channels(), bytes.data(), bytes.size(), "x");
                const auto t2 = std::chrono::steady_clock::now();
                if (back != k) {
                    std::fprintf(stderr, "round trip failed: %s\n", v.name);
                    return 1;
                }
                std::printf("%-10s step %5.2f%% %-28s %8.3f bits/cp %8.3f bpav  entropy %6.3f  enc %.2f s dec %.3f s (%.1f M/s)\n",
                            a.name().c_str(), std::atof(argv[s]), v.name, 8.0 * double(bytes.size()) / double(n),
                            8.0 * double(bytes.size()) / double(m.activeVoxelCount()), rep.entropyBits / double(n),
                            std::chrono::duration<double>(t1 - t0).count(), std::chrono::duration<double>(t2 - t1).count(),
                            double(n * size_t(a.channels())) / 1e6 / std::chrono::duration<double>(t2 - t1).count());
            }
        }
    }
    return 0;
}
