#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Install tsvdb from the build tree into a temporary prefix, then build against it, through
# find_package: the consumer (a one-cell model), a translation unit that includes every
# installed header (each must compile on its own), and the README's C++ example, which is run.
set -euo pipefail
build=$1
readme=${2:-}
src=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cmake --install "$build" --prefix "$work/prefix" >/dev/null
mkdir -p "$work/src"
cp "$src/CMakeLists.txt" "$src/consumer.cc" "$work/src/"
# One source per installed header, so that a header missing an include of its own fails.
n=0
: > "$work/src/headers.cmake"
while IFS= read -r h; do
  rel=${h#"$work/prefix/include/"}
  n=$((n + 1))
  printf '#include <%s>\n' "$rel" > "$work/src/header_$n.cc"
  echo "list(APPEND TSVDB_HEADER_SOURCES header_$n.cc)" >> "$work/src/headers.cmake"
done < <(find "$work/prefix/include/tsvdb" -name '*.h' | sort)
[ "$n" -gt 20 ] || { echo "only $n headers installed" >&2; exit 1; }
# The README's C++ example (the block after "<!-- example: cpp -->").
if [ -n "$readme" ]; then
  awk '/<!-- example: cpp -->/{f=1; next} f && /^```cpp/{g=1; next} g && /^```/{exit} g' "$readme" > "$work/src/example.cc"
  [ -s "$work/src/example.cc" ] || { echo "$readme has no C++ example block" >&2; exit 1; }
fi
cmake -S "$work/src" -B "$work/build" -G Ninja -DCMAKE_PREFIX_PATH="$work/prefix" >/dev/null
cmake --build "$work/build" >/dev/null
export LD_LIBRARY_PATH="$work/prefix/lib:${LD_LIBRARY_PATH:-}"
"$work/build/consumer" "$work/model.ts"
echo "$n installed headers compile on their own"
if [ -n "$readme" ]; then
  (cd "$work" && "$work/build/example")
  [ -s "$work/sphere.ts" ] && [ -s "$work/sphere.png" ] || { echo "the README example wrote no model or image" >&2; exit 1; }
  echo "the README's C++ example ran"
fi
# The installed Python package, when it was built: imports and reads the consumer's model.
pkg=$(find "$work/prefix/lib" -path '*dist-packages/tsvdb/__init__.py' 2>/dev/null | head -1)
if [ -n "$pkg" ]; then
  PYTHONPATH=$(dirname "$(dirname "$pkg")") /usr/bin/python3 -c "
import sys, numpy as np, tsvdb
v = tsvdb.read(sys.argv[1]).sample(np.array([[4.0, 4.0, 4.0]]), world=False)[0]
assert abs(v - 0.5) < 1e-6, v
print('the installed Python package reads and samples a model')" "$work/model.ts"
fi
