// SPDX-License-Identifier: Apache-2.0
/// @file FuzzVolumeFile.cc
/// @brief libFuzzer target for the NRRD and NIfTI-1 readers: the input is written to a file
/// (the readers take paths) and parsed as both; any exception but tsvdb's is a bug.
#include <tsvdb/Exception.h>
#include <tsvdb/io/VolumeFile.h>

#include <cstdio>
#include <string>
#include <unistd.h>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size)
{
    static const std::string base = "/tmp/tsvdb_fuzz_volume." + std::to_string(::getpid());
    for (const char* ext : {".nrrd", ".nii"}) {
        const std::string path = base + ext;
        FILE* f = std::fopen(path.c_str(), "wb");
        if (!f) return 0;
        std::fwrite(data, 1, size, f);
        std::fclose(f);
        try {
            (void)tsvdb::io::readVolume(path, nullptr);
        } catch (const tsvdb::Exception&) {
        }
        std::remove(path.c_str());
    }
    return 0;
}
