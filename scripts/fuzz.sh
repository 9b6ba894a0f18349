#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Build the libFuzzer targets with clang (ASan + UBSan) and fuzz the .ts reader, the NRRD /
# NIfTI readers, then the text parsers (option values, transfer functions, palettes, features).
#   scripts/fuzz.sh [seconds=120]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
secs=${1:-120}
"$root/scripts/setup.sh"
if ! command -v clang++-14 >/dev/null; then
  apt-get install -y -q --no-install-recommends clang-14 libclang-rt-14-dev >/dev/null
fi
build=$root/build-fuzz
# clang with libstdc++ calls libatomic for std::atomic of sizes without lock-free instructions.
CXX=clang++-14 cmake -S "$root" -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo \
  -DTSVDB_BUILD_FUZZ=ON -DTSVDB_BUILD_TESTS=OFF -DTSVDB_BUILD_TOOLS=OFF -DTSVDB_BUILD_BENCH=OFF \
  -DCMAKE_CXX_FLAGS="-fsanitize=fuzzer-no-link,address,undefined -fno-omit-frame-pointer" \
  -DCMAKE_EXE_LINKER_FLAGS="-fsanitize=address,undefined" -DCMAKE_SHARED_LINKER_FLAGS="-fsanitize=address,undefined" \
  -DCMAKE_CXX_STANDARD_LIBRARIES="-latomic" >/dev/null
cmake --build "$build"
corpus=$build/corpus
mkdir -p "$corpus"
"$build/tests/fuzz/fuzz_make_corpus" "$corpus"
"$build/tests/fuzz/fuzz_tsfile" -max_total_time="$secs" -max_len=4096 -rss_limit_mb=2048 "$corpus"
# The dense-volume readers (NRRD, NIfTI-1), seeded with small valid headers.
vcorpus=$build/corpus-volume
mkdir -p "$vcorpus"
printf 'NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\nendian: little\nencoding: raw\nspacings: 1 1 1\n\n0123456789abcdef' > "$vcorpus/a.nrrd"
"$build/tests/fuzz/fuzz_volumefile" -max_total_time="$secs" -max_len=1024 -rss_limit_mb=2048 "$vcorpus"
# The text parsers: the first byte picks the parser (see tests/fuzz/FuzzText.cc).
tcorpus=$build/corpus-text
mkdir -p "$tcorpus"
printf '\x001,2,3' > "$tcorpus/numbers"
printf '\x010.5,1,2' > "$tcorpus/triple"
printf '\x020.9,0.3,0.2;0.2,0.6,0.9' > "$tcorpus/palette"
printf '\x03skin:0.1:0.5:8,8,8;9,9,9' > "$tcorpus/feature"
printf '\x040:0,0,0,0;0.5:1,0.5,0,0.2;1:1,1,1,1' > "$tcorpus/spec"
printf '\x04ramp:0.1:0.9' > "$tcorpus/ramp"
printf '\x05# value r g b a\n0 0 0 0 0\n0.5 1 0.5 0 0.3\n1 1 1 1 1\n' > "$tcorpus/table"
"$build/tests/fuzz/fuzz_text" -max_total_time="$secs" -max_len=512 -rss_limit_mb=2048 "$tcorpus"
