// SPDX-License-Identifier: Apache-2.0
/// @file FuzzTsFile.cc
/// @brief libFuzzer target for the .ts reader: any input must give a model or a FormatError.
#include <tsvdb/Exception.h>
#include <tsvdb/io/TsFile.h>

#include <cstdint>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size)
{
    try {
        tsvdb::model::TSplineVolume m = tsvdb::io::deserializeModel(data, size, "fuzz.ts");
        tsvdb::model::EvalResult r;
        if (m.attributeCount()) m.evalIndex(0, {0.5, 0.5, 0.5}, 2, r, false);
    } catch (const tsvdb::FormatError&) {
    }
    return 0;
}
