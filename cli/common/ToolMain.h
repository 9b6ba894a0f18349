// SPDX-License-Identifier: Apache-2.0
/// @file ToolMain.h
/// @brief What every tsvdb tool's main does the same way: parse with CLI11, print -h/--version
/// to stdout (exit 0), and report bad usage as one `prog: message` line (exit 2).
#pragma once

#include <tsvdb/Exception.h>
#include <tsvdb/io/SameFile.h>

#include <CLI/CLI.hpp>
#include <tbb/global_control.h>

#include <iostream>
#include <memory>
#include <string>
#include <vector>

namespace tsvdb {
namespace tool {

/// Exit code for bad usage.
constexpr int kUsageError = 2;

/// Parse @a argv into @a app. Returns -1 to go on, or the exit code to return from main.
inline int parse(CLI::App& app, int argc, char** argv, const std::string& prog)
{
    try {
        app.parse(argc, argv);
    } catch (const CLI::ParseError& e) {
        if (e.get_exit_code() != 0) {
            std::cerr << prog << ": " << e.what() << " (see --help)\n";
            return kUsageError;
        }
        return app.exit(e); // --help / --version
    }
    return -1;
}

/// Refuse (one `prog: message` line, exit 2) an output that is the same file as an input or as
/// another output, before any work. Returns -1 to go on, or the exit code to return from main.
inline int refuseOverwritingInputs(const std::string& prog, const std::vector<io::ToolFile>& inputs,
                                   const std::vector<io::ToolFile>& outputs)
{
    try {
        io::checkOutputsAreNotInputs(inputs, outputs);
    } catch (const Exception& e) {
        std::cerr << prog << ": " << e.what() << "\n";
        return kUsageError;
    }
    return -1;
}

/// Cap TBB at @a threads workers while the returned object lives (0 = no cap: all cores).
inline std::unique_ptr<tbb::global_control> limitThreads(int threads)
{
    if (threads <= 0) return nullptr;
    return std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism, size_t(threads));
}

} // namespace tool
} // namespace tsvdb
