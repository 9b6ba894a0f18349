#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Set up everything, then run the main job on the built-in sample: generate a fog-sphere VDB
# with OpenVDB's vdb_tool, build a T-spline model of it, and describe the model with tsinfo.
# Outputs go to ${OUT_DIR:-out/}.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
"$root/scripts/setup.sh"
"$root/scripts/build.sh"
bin=${BUILD_DIR:-$root/build}/cli
out=${OUT_DIR:-$root/out}
mkdir -p "$out"
vdb_tool -sphere d=128 r=1 -ls2fog -write "$out/sphere.vdb" >/dev/null
"$bin/tssample" "$out/sphere.vdb" "$out/sphere.ts"
"$bin/tsinfo" "$out/sphere.ts"
echo "model written to $out/sphere.ts"
