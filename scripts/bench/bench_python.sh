#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Python against C++: tsvdb.Model.sample (one thread) against ModelSampler's batched
# wsSample (bench_sampler, one thread) on the same model and the same 1M random world points,
# medians of RUNS passes each; prints the rates and the ratio (the Python target is >= 0.8).
#   scripts/bench/bench_python.sh [size=96] [points=1000000]
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
build=${BUILD_DIR:-$root/build}
size=${1:-96}
npts=${2:-1000000}
runs=${RUNS:-5}
out=$root/out/bench
mkdir -p "$out"
model=$out/python_sample$size.ts
if [ ! -s "$model" ]; then
  "$build/cli/tssample" "$out/python_sample$size.vdb" "$size" >/dev/null
  "$build/converters/vdb2ts" "$out/python_sample$size.vdb" "$model" >/dev/null
fi
points=$out/python_points.f64
PYTHONPATH=$build/python /usr/bin/python3 - "$model" "$points" "$npts" <<'PY'
import sys
import numpy as np
import tsvdb
model_path, points_path, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
info = tsvdb.read(model_path, lazy=True).info()
lo, hi = np.array(info["domain_world"]["min"]), np.array(info["domain_world"]["max"])
p = np.random.default_rng(1).uniform(lo, hi, size=(n, 3))
p.tofile(points_path)
PY
# Python and C++ alternate, RUNS rounds of 3 timed passes each (this machine's speed drifts
# between runs; a ratio within one round is the fair comparison), then the medians.
rounds=$out/python_rounds.txt
: > "$rounds"
for i in $(seq "$runs"); do
  PYTHONPATH=$build/python /usr/bin/python3 - "$model" "$points" "$npts" 3 > "$out/python_rate.txt" <<'PY'
import sys, time
import numpy as np
import tsvdb
model_path, points_path, n, runs = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
p = np.fromfile(points_path).reshape(-1, 3)
scalar = [a["name"] for a in tsvdb.read(model_path, lazy=True).info()["attributes"] if a["type"] == "float"][0]
line = [scalar]
for lazy in (False, True):
    m = tsvdb.read(model_path, lazy=lazy)
    m.sample(p, attribute=scalar, threads=1)  # a lazy model extracts the touched cells: not counted
    rates = []
    for _ in range(runs):
        t = time.perf_counter()
        v = m.sample(p, attribute=scalar, threads=1)
        rates.append(n / (time.perf_counter() - t))
    line += ["%.6g" % float(np.median(rates))]
print(" ".join(line))
PY
  read -r attr py_eager py_lazy < "$out/python_rate.txt"
  cpp=$("$build/scripts/bench/bench_sampler" "$model" "$points" 3 "$attr")
  eager=$(echo "$cpp" | awk '/^eager:/{print $2}')
  lazy=$(echo "$cpp" | awk '/^lazy:/{print $2}')
  echo "$py_eager $eager $py_lazy $lazy" >> "$rounds"
done
echo "attribute '$attr', $npts random world points in the domain, one thread, points/s (median of $runs rounds):"
sort -n "$rounds" | awk '{ r1[NR] = $1 / $2; r2[NR] = $3 / $4; pe[NR] = $1; e[NR] = $2; pl[NR] = $3; l[NR] = $4 }
  function med(a, n,   i, j, t) { for (i = 1; i <= n; ++i) for (j = i + 1; j <= n; ++j) if (a[j] < a[i]) { t = a[i]; a[i] = a[j]; a[j] = t }
                                   return a[int((n + 1) / 2)] }
  END { n = NR
        printf "  eager model: Python %.3g, C++ %.3g, ratio %.3f\n", med(pe, n), med(e, n), med(r1, n)
        printf "  lazy model:  Python %.3g, C++ %.3g, ratio %.3f\n", med(pl, n), med(l, n), med(r2, n)
        printf "  (target: Python >= 0.8 x C++)\n" }'
