#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Rendering benchmark (the tsrender issue): a vdb_tool fog sphere, fitted with vdb2ts at 1%
# (once; the model is kept in $BENCH_CACHE), rendered at the same camera by vdb_render with
# its defaults on the source .vdb and by tsrender in its vdb_render look on the model.
# Prints medians of RUNS runs, the time ratio, PSNR of tsrender's image against
# vdb_render's, samples per ray, evaluations per second per core, the 1-vs-2 thread speed-up,
# and the --no-skip evaluation ratio.
#   scripts/bench/bench_render.sh [sphere-diameter=256] [WxH=1920x1080]
# FIT_ARGS passes options to vdb2ts (default none: the 1% fit). At d=256 that fit takes about
# 6 minutes and 18 GB on 2 cores, once (1.9M control points; the vdb2ts issue).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
build=${BUILD_DIR:-$root/build}
runs=${RUNS:-3}
diam=${1:-256}
res=${2:-1920x1080}
cache=${BENCH_CACHE:-$root/out/bench}
mkdir -p "$cache"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
FIT_ARGS=${FIT_ARGS:-}
tag=$(echo "$FIT_ARGS" | tr -c 'a-zA-Z0-9\n' '_')
vdb="$cache/fog$diam.vdb"
model="$cache/fog$diam$tag.ts"
[ -s "$vdb" ] || vdb_tool -sphere d="$diam" r=1 -ls2fog -write "$vdb" >/dev/null 2>&1
if [ ! -s "$model" ] || [ "$model" -ot "$build/converters/vdb2ts" ]; then
  echo "fitting $vdb with vdb2ts $FIT_ARGS (once; cached as $model) ..."
  # shellcheck disable=SC2086
  "$build/converters/vdb2ts" "$vdb" "$model" $FIT_ARGS --stats "$cache/fog$diam$tag.fit.json" | tail -2
fi
echo "model: $model (vdb2ts $FIT_ARGS)"
cam=(-translate 0,0,3 -res "$res")
median() { sort -g | awk '{ a[NR] = $1 } END { print (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2 }'; }
seconds() { /usr/bin/time -f %e "$@" 2>&1 >/dev/null | tail -1; }
for i in $(seq "$runs"); do
  seconds vdb_render "$vdb" "$work/vr.exr" "${cam[@]}" >> "$work/vr.t"
  seconds "$build/cli/tsrender" "$model" "$work/ts.exr" "${cam[@]}" --stats "$work/ts.$i.json" >> "$work/ts.t"
  seconds "$build/cli/tsrender" "$model" "$work/ts1.exr" "${cam[@]}" -cpus 1 --stats "$work/ts1.$i.json" >> "$work/ts1.t"
done
"$build/cli/tsrender" "$model" "$work/noskip.exr" "${cam[@]}" --no-skip --stats "$work/noskip.json" >/dev/null
tv=$(median < "$work/vr.t"); tt=$(median < "$work/ts.t"); t1=$(median < "$work/ts1.t")
psnr=$("$build/scripts/bench/exrdiff" "$work/vr.exr" "$work/ts.exr")
/usr/bin/python3 - "$work" "$runs" "$tv" "$tt" "$t1" "$psnr" "$diam" "$res" <<'PY'
import json, statistics, sys
work, runs, tv, tt, t1, psnr, diam, res = sys.argv[1], int(sys.argv[2]), *map(float, sys.argv[3:6]), sys.argv[6], sys.argv[7], sys.argv[8]
st = [json.load(open(f"{work}/ts.{i}.json")) for i in range(1, runs + 1)]
s1 = [json.load(open(f"{work}/ts1.{i}.json")) for i in range(1, runs + 1)]
ns = json.load(open(f"{work}/noskip.json"))
r = st[0]
rs = statistics.median(x["render_seconds"] for x in st)
r1 = statistics.median(x["render_seconds"] for x in s1)
print(f"== fog sphere d={diam}, {res}, -translate 0,0,3, medians of {runs} runs (wall, whole program)")
print(f"   vdb_render {tv:.2f} s   tsrender {tt:.2f} s   ratio tsrender/vdb_render {tt/tv:.2f}")
print(f"   tsrender: setup {r['setup_seconds']:.2f} s (shadow grid {r['shadow_grid_points']} points, "
      f"{r['shadow_grid_evaluated']} evaluated; {r['extracted_elements']} Bezier elements extracted, in "
      f"{r['cut_cells']} of {r['cells']} cells), "
      f"render {rs:.2f} s; {r['samples_per_ray']:.2f} samples/ray; "
      f"{r['evaluations']/r1/1e6:.2f} M evaluations/s on one core (the render phase includes the lazy "
      f"extraction and shadow columns)")
print(f"   threads: 1 core {t1:.2f} s wall, 2 cores {tt:.2f} s; render-phase speed-up {r1/rs:.2f}x")
print(f"   skipping: {ns['evaluations']/r['evaluations']:.2f}x fewer evaluations than --no-skip "
      f"({r['skip_boxes']} skipping boxes in {r['blocks']} active blocks)")
print(f"   image against vdb_render's: {psnr}")
PY
