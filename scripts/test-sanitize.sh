#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Build tsvdb with AddressSanitizer + UndefinedBehaviorSanitizer (GCC, -O1) into
# ${SAN_BUILD_DIR:-build-asan} and run the unit and tool tests there. Any sanitizer report fails
# the test that triggered it: ASan and UBSan stop the process with exit code 99, which no tool
# uses, so a tool test that expects a clean error exit (1 or 2) sees the difference.
#   scripts/test-sanitize.sh [ctest arguments]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
build=${SAN_BUILD_DIR:-$root/build-asan}
"$root/scripts/setup.sh"
BUILD_DIR=$build BUILD_TYPE=RelWithDebInfo "$root/scripts/build.sh" -DTSVDB_SANITIZE=ON -DTSVDB_BUILD_BENCH=OFF \
  -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -g1"
export ASAN_OPTIONS=exitcode=99:detect_leaks=1:strict_string_checks=1
export UBSAN_OPTIONS=halt_on_error=1:exitcode=99:print_stacktrace=1
cd "$build"
ctest -j"$(nproc)" --output-on-failure --timeout 1800 "$@"
