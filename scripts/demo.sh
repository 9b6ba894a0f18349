#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Set up everything, then run the main job on the built-in sample: write the procedural
# colour + opacity volume (tssample), fit it with vdb2ts at 1% tolerance, describe the model
# with tsinfo, and render it with tsrender (EXR + PNG preview). Outputs go to ${OUT_DIR:-out/}.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
"$root/scripts/setup.sh"
"$root/scripts/build.sh"
build=${BUILD_DIR:-$root/build}
out=${OUT_DIR:-$root/out}
mkdir -p "$out"
"$build/cli/tssample" "$out/sample.vdb" 32
"$build/converters/vdb2ts" "$out/sample.vdb" "$out/sample.ts" --stats "$out/sample_stats.json" \
  --error-grid "$out/sample_error.vdb" --progress
"$build/cli/tsinfo" "$out/sample.ts"
"$build/cli/tsrender" "$out/sample.ts" "$out/sample.exr" -res 960x540 -translate 70,55,80 \
  --stats "$out/sample_render.json" -v
"$build/cli/tsrender" "$out/sample.ts" "$out/sample.png" -res 960x540 -translate 70,55,80
echo "model written to $out/sample.ts (fit statistics in $out/sample_stats.json)"
echo "image written to $out/sample.exr (RGBA + Z) and $out/sample.png (preview)"
