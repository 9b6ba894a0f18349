#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Build and run the benchmarks; each prints medians and ratios against the peers it runs.
#   scripts/bench/run.sh [all|eval|python|fit|render|compact]
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
"$root/scripts/setup.sh"
"$root/scripts/build.sh" -DTSVDB_BUILD_BENCH=ON
build=${BUILD_DIR:-$root/build}
what=${1:-all}
if [ "$what" = all ] || [ "$what" = eval ]; then
  echo "== evaluation: T-spline vs OpenVDB samplers (random points) =="
  "$build/scripts/bench/bench_eval" 128 2000000 5
fi
if [ "$what" = all ] || [ "$what" = python ]; then
  echo "== Python: tsvdb.Model.sample against ModelSampler (1M random points, one thread) =="
  "$root/scripts/bench/bench_python.sh" "${PYTHON_SIZE:-96}" "${PYTHON_POINTS:-1000000}"
fi
if [ "$what" = all ] || [ "$what" = fit ]; then
  echo "== fitting: vdb2ts at 1% =="
  "$root/scripts/bench/bench_fit.sh" "${FIT_SIZE:-48}" "${FIT_SPHERE:-48}"
fi
if [ "$what" = all ] || [ "$what" = render ]; then
  echo "== rendering: tsrender vs vdb_render =="
  "$root/scripts/bench/bench_render.sh" "${RENDER_SPHERE:-256}" "${RENDER_RES:-1920x1080}"
fi
if [ "$what" = all ] || [ "$what" = compact ]; then
  echo "== compactness: .ts against the source .vdb, ZFP, SZ3 and SPERR at the same max error =="
  "$root/scripts/bench/bench_compact.sh" "${COMPACT_TOLERANCES:-1}"
fi
