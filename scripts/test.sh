#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Set up everything (system packages), build, and run the whole test suite.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
"$root/scripts/setup.sh"
"$root/scripts/build.sh"
cd "${BUILD_DIR:-$root/build}"
ctest -j"$(nproc)" --output-on-failure --timeout 900
