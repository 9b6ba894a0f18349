#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Fitting benchmark: vdb2ts at 1% on the procedural colour + opacity volume and on a vdb_tool
# fog sphere. Prints the median wall time of RUNS runs, peak memory, control points as a
# fraction of samples, and bits per active voxel of the .ts file beside the source .vdb's.
# Reference peer figures (not runnable here): the thesis prototype fitted 256^3 (Fuby) in
# 1017 s; its rate is printed as a ratio.
#   scripts/bench/bench_fit.sh [procedural-size=64] [sphere-diameter=64]
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
build=${BUILD_DIR:-$root/build}
runs=${RUNS:-3}
size=${1:-64}
diam=${2:-64}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$build/cli/tssample" "$work/procedural.vdb" "$size"
vdb_tool -sphere d="$diam" r=1 -ls2fog -write "$work/sphere.vdb" >/dev/null 2>&1
for name in procedural sphere; do
  for i in $(seq "$runs"); do
    "$build/converters/vdb2ts" "$work/$name.vdb" "$work/$name.ts" --stats "$work/$name.$i.json" > /dev/null 2>&1
  done
  /usr/bin/python3 - "$work" "$name" "$runs" <<'PY'
import json, os, statistics, sys
work, name, runs = sys.argv[1], sys.argv[2], int(sys.argv[3])
stats = [json.load(open(f"{work}/{name}.{i}.json")) for i in range(1, runs + 1)]
s = stats[0]
secs = statistics.median(x["seconds"] for x in stats)
mem = max(x["peak_memory_mb"] for x in stats)
vdb_bytes = os.path.getsize(f"{work}/{name}.vdb")
vox = s["active_voxels"]
samples = sum(a["samples"] for a in s["attributes"]) / len(s["attributes"])
print(f"== {name}: {vox} active voxels, {len(s['attributes'])} attribute(s), median of {runs} runs")
for a in s["attributes"]:
    print(f"   {a['name']:<16} samples {a['samples']:>9}  control points {a['control_points']:>9} "
          f"({a['control_points']/a['samples']:.3f} per sample)  max {a['max_error_pct']:.3f}%  "
          f"mean {a['mean_error_pct']:.4f}%  iterations {len(a['iterations'])}  "
          f"{'reached' if a['tolerance_reached'] else 'NOT reached'}")
print(f"   wall {secs:.2f} s, peak memory {mem:.0f} MB")
print(f"   bits per active voxel: .ts {8*s['file_bytes']/vox:.2f}, source .vdb {8*vdb_bytes/vox:.2f} "
      f"(ratio {s['file_bytes']/vdb_bytes:.2f})")
thesis_rate = 256**3 / 1017.2   # samples per second, thesis Table 1 (Fuby)
print(f"   fit rate {samples/secs:.0f} samples/s per attribute set; thesis prototype {thesis_rate:.0f} "
      f"(ratio {samples/secs/thesis_rate:.2f})")
PY
done
