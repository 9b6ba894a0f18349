// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/util/Memory.h>

#include <tsvdb/Exception.h>
#include <tsvdb/util/Parse.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <sys/resource.h>
#include <unistd.h>

namespace tsvdb {
namespace util {

namespace {

/// The first number of a one-line file ("max" or unreadable: 0).
uint64_t readNumberFile(const std::string& path)
{
    std::ifstream in(path);
    std::string word;
    if (!(in >> word) || word.empty() || !std::isdigit(static_cast<unsigned char>(word[0]))) return 0;
    return std::strtoull(word.c_str(), nullptr, 10);
}

/// The limit minus the usage of this process's cgroup, or 0 when it has no limit.
uint64_t cgroupHeadroom()
{
    std::ifstream in("/proc/self/cgroup");
    std::string line;
    while (std::getline(in, line)) {
        // v2: "0::/path"; v1: "N:memory:/path"
        const size_t a = line.find(':'), b = line.find(':', a + 1);
        if (a == std::string::npos || b == std::string::npos) continue;
        const std::string controllers = line.substr(a + 1, b - a - 1), path = line.substr(b + 1);
        uint64_t limit = 0, usage = 0;
        if (controllers.empty()) {
            limit = readNumberFile("/sys/fs/cgroup" + path + "/memory.max");
            usage = readNumberFile("/sys/fs/cgroup" + path + "/memory.current");
            if (!limit) { // a namespaced cgroup sees itself at the root
                limit = readNumberFile("/sys/fs/cgroup/memory.max");
                usage = readNumberFile("/sys/fs/cgroup/memory.current");
            }
        } else if (controllers.find("memory") != std::string::npos) {
            limit = readNumberFile("/sys/fs/cgroup/memory" + path + "/memory.limit_in_bytes");
            usage = readNumberFile("/sys/fs/cgroup/memory" + path + "/memory.usage_in_bytes");
            if (limit >= (uint64_t(1) << 60)) limit = 0; // v1's "unlimited"
        }
        if (limit) return limit > usage ? limit - usage : 1;
    }
    return 0;
}

} // namespace

uint64_t availableMemoryBytes()
{
    uint64_t avail = 0;
    std::ifstream in("/proc/meminfo");
    std::string key;
    uint64_t kb = 0;
    std::string unit;
    while (in >> key >> kb) {
        std::getline(in, unit);
        if (key == "MemAvailable:") {
            avail = kb * 1024;
            break;
        }
    }
    const uint64_t cg = cgroupHeadroom();
    if (cg && (!avail || cg < avail)) avail = cg;
    return avail;
}

uint64_t residentBytes()
{
    std::ifstream in("/proc/self/statm");
    uint64_t size = 0, resident = 0;
    if (!(in >> size >> resident)) return 0;
    return resident * uint64_t(::sysconf(_SC_PAGESIZE));
}

uint64_t peakResidentBytes()
{
    struct rusage ru;
    if (getrusage(RUSAGE_SELF, &ru) != 0) return 0;
    return uint64_t(ru.ru_maxrss) * 1024u; // kilobytes on Linux
}

uint64_t parseMemorySize(const std::string& s, const std::string& what)
{
    std::string t = s;
    while (!t.empty() && std::isspace(static_cast<unsigned char>(t.back()))) t.pop_back();
    auto bad = [&]() -> ValueError {
        return ValueError(what + ": expected a size such as 4G, 512M or 800K (powers of 1024), got '" + s + "'");
    };
    // optional "B" / "iB" after the unit letter
    if (t.size() >= 2 && (t.back() == 'B' || t.back() == 'b') && std::isalpha(static_cast<unsigned char>(t[t.size() - 2])))
        t.pop_back();
    if (t.size() >= 2 && t.back() == 'i') t.pop_back();
    double scale = 1.0;
    if (!t.empty()) {
        switch (std::toupper(static_cast<unsigned char>(t.back()))) {
        case 'K': scale = 1024.0; break;
        case 'M': scale = 1024.0 * 1024.0; break;
        case 'G': scale = 1024.0 * 1024.0 * 1024.0; break;
        case 'T': scale = 1024.0 * 1024.0 * 1024.0 * 1024.0; break;
        default: break;
        }
        if (scale > 1.0) t.pop_back();
    }
    double v = 0.0;
    try {
        v = parseNumber(t, what);
    } catch (const ValueError&) {
        throw bad();
    }
    const double bytes = v * scale;
    if (!(bytes >= 1.0 && bytes < 1.8e19)) throw bad();
    return uint64_t(bytes);
}

std::string formatBytes(uint64_t bytes)
{
    static const char* units[] = {"bytes", "KB", "MB", "GB", "TB", "PB"};
    double v = double(bytes);
    int u = 0;
    while (v >= 1024.0 && u < 5) {
        v /= 1024.0;
        ++u;
    }
    char buf[32];
    if (u == 0) std::snprintf(buf, sizeof(buf), "%llu bytes", (unsigned long long)bytes);
    else std::snprintf(buf, sizeof(buf), "%.3g %s", v, units[u]);
    return buf;
}

void checkMemory(uint64_t needed, uint64_t inUse, uint64_t limit, const std::string& what, const std::string& hint)
{
    if (!limit || inUse + needed <= limit) return;
    throw ResourceError(what + " needs about " + formatBytes(needed) + " more (" + formatBytes(inUse) +
                        " in use), over the memory limit of " + formatBytes(limit) + (hint.empty() ? "" : ": " + hint));
}

} // namespace util
} // namespace tsvdb
