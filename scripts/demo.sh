#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Set up everything, then run the main job on the built-in sample: write the procedural
# colour + opacity volume (tssample, ${DEMO_SIZE:-128}^3), fit it with vdb2ts at 1% tolerance
# (with a progress bar), describe the model with tsinfo, and render it with tsrender, framed
# (EXR + PNG preview). Outputs go to ${OUT_DIR:-out/}.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
"$root/scripts/setup.sh"
"$root/scripts/build.sh"
build=${BUILD_DIR:-$root/build}
out=${OUT_DIR:-$root/out}
mkdir -p "$out"
n=${DEMO_SIZE:-128}
"$build/cli/tssample" "$out/sample.vdb" "$n"
"$build/converters/vdb2ts" "$out/sample.vdb" "$out/sample.ts" --stats "$out/sample_stats.json" \
  --error-grid "$out/sample_error.vdb" --progress
"$build/cli/tsinfo" "$out/sample.ts"
# The camera looks from above one corner and backs off until the object fills the image.
# A thin look (--opacity-scale) shows the inclusions behind the faces.
view=(-res 960x540 -translate "$((n * 11 / 10)),$((n * 85 / 100)),$((n * 125 / 100))" --autoframe --opacity-scale 0.03)
"$build/cli/tsrender" "$out/sample.ts" "$out/sample.exr" "${view[@]}" --stats "$out/sample_render.json" -v
"$build/cli/tsrender" "$out/sample.ts" "$out/sample.png" "${view[@]}"
echo "model written to $out/sample.ts (fit statistics in $out/sample_stats.json)"
echo "image written to $out/sample.exr (RGBA + Z) and $out/sample.png (preview)"
