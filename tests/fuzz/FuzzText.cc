// SPDX-License-Identifier: Apache-2.0
/// @file FuzzText.cc
/// @brief libFuzzer target for the text the tools parse: option values (numbers, lists,
/// X,Y,Z triples, colour palettes, tsclassify features) and transfer functions (the inline
/// spec and table files). The first byte picks the parser, the rest is its text; any exception
/// but tsvdb's is a bug, as is any sanitizer report. A parsed transfer function is evaluated.
#include <tsvdb/Exception.h>
#include <tsvdb/classify/RegionGrowing.h>
#include <tsvdb/render/TransferFunction.h>
#include <tsvdb/util/Parse.h>

#include <cstdio>
#include <string>
#include <unistd.h>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size)
{
    if (size == 0) return 0;
    const std::string text(reinterpret_cast<const char*>(data) + 1, size - 1);
    using tsvdb::render::TransferFunction;
    auto use = [](const TransferFunction& tf) {
        double d = 0.0;
        for (double v : {-1e30, -1.0, 0.0, 0.25, 0.5, 1.0, 1e30}) (void)tf(v, &d);
        (void)tf.maxOpacity(-1.0, 2.0);
    };
    try {
        switch (data[0] % 6) {
        case 0: (void)tsvdb::util::parseNumbers(text, "--flag"); break;
        case 1: (void)tsvdb::util::parseTriple(text, "--flag"); break;
        case 2: (void)tsvdb::util::parseColours(text, "--palette"); break;
        case 3: (void)tsvdb::classify::parseFeature(text); break;
        case 4: use(TransferFunction::parse(text)); break;
        case 5: {
            static const std::string path = "/tmp/tsvdb_fuzz_transfer." + std::to_string(::getpid());
            FILE* f = std::fopen(path.c_str(), "wb");
            if (!f) return 0;
            std::fwrite(text.data(), 1, text.size(), f);
            std::fclose(f);
            try {
                use(TransferFunction::readTable(path));
            } catch (const tsvdb::Exception&) {
            }
            std::remove(path.c_str());
            break;
        }
        }
    } catch (const tsvdb::Exception&) {
    }
    return 0;
}
