// SPDX-License-Identifier: Apache-2.0
/// @file Memory.h
/// @brief Memory budgets: what the system can still give this process, what it holds, and
/// the "--max-memory 4G" sizes of the tools. Linux: /proc and the cgroup (v2 or v1) limits.
#pragma once

#include <cstdint>
#include <string>

namespace tsvdb {
namespace util {

/// Bytes this process could still allocate without swapping: MemAvailable of /proc/meminfo,
/// or less where the process's cgroup limit leaves less. 0 when unknown.
uint64_t availableMemoryBytes();

/// Resident bytes of this process now (/proc/self/statm); 0 when unknown.
uint64_t residentBytes();

/// The largest resident size this process has had so far (getrusage's ru_maxrss).
uint64_t peakResidentBytes();

/// A size such as "4G", "512M", "1.5G", "800K", "2T" (powers of 1024; an optional trailing
/// "B" or "iB") or plain bytes. @throw ValueError naming @a what unless it is a positive,
/// finite size.
uint64_t parseMemorySize(const std::string& s, const std::string& what);

/// "1.46 GB" style (powers of 1024), for messages.
std::string formatBytes(uint64_t bytes);

/// @throw ResourceError "WHAT needs about X more (Y in use), over the memory limit of Z[: HINT]"
/// when @a inUse + @a needed exceeds @a limit (0: no limit).
void checkMemory(uint64_t needed, uint64_t inUse, uint64_t limit, const std::string& what, const std::string& hint);

} // namespace util
} // namespace tsvdb
