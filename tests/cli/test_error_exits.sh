#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Every tool, given bad input or a bad option, exits non-zero (not by a signal) with one line on
# stderr naming the file or the flag, leaves every input byte for byte as it was, and leaves no
# file behind: no output, no partial output, no temporary file.
set -euo pipefail
source "$(dirname "$0")/common.sh"
vdb2ts=$1 ts2vdb=$2 vol2vdb=$3 tsclassify=$4 tsrender=$5 tssample=$6 tsinfo=$7
work=$(mktemp -d)
logs=$(mktemp -d)
trap 'rm -rf "$work" "$logs"' EXIT
cd "$work"

"$tssample" in.vdb 16
"$vdb2ts" in.vdb model.ts --max-iterations 1 >/dev/null
head -c 4096 /dev/urandom > random.bin
head -c 2000 in.vdb > truncated.vdb
head -c 300 model.ts > truncated.ts
cp model.ts flipped.ts
printf '\x5a' | dd of=flipped.ts bs=1 seek=200 conv=notrunc status=none
head -c 4096 /dev/urandom > vol.raw
printf 'NRRD0004\ntype: uint8\ndimension: 3\nsizes: 16 16 16\nencoding: raw\ndata file: vol.raw\n' > vol.nhdr
printf 'NRRD0004\ntype: uint8\ndimension: 3\nsizes: 16 16 16\nencoding: raw\ndata file: missing.raw\n' > nodata.nhdr
printf '0:0,0,0,0;0.5:1,1' > bad.transfer
mkdir inputs_are_here
inputs=(in.vdb model.ts random.bin truncated.vdb truncated.ts flipped.ts vol.raw vol.nhdr nodata.nhdr bad.transfer)
sums() { sha256sum "${inputs[@]}"; }
before=$(sums)
listing=$(ls -A)

# bad TOOL WANT ARGS...: refused (expect_error: non-zero, one line holding WANT), not by a
# signal, inputs unchanged, nothing new in the folder.
bad() {
  local tool=$1 want=$2; shift 2
  local what rc
  what="$(basename "$tool") $*"
  expect_error "$tool" "$want" "$@"
  set +e
  "$tool" "$@" >/dev/null 2>&1
  rc=$?
  set -e
  [ $rc -lt 128 ] || fail "$what ended by signal $((rc - 128))"
  rm -f stdout.txt stderr.txt
  [ "$(sums)" = "$before" ] || fail "$what modified an input"
  [ "$(ls -A)" = "$listing" ] || fail "$what left files behind: $(ls -A)"
}

# vdb2ts: unreadable inputs, bad option values, an output it cannot create
bad "$vdb2ts" missing.vdb missing.vdb out.ts
bad "$vdb2ts" random.bin random.bin out.ts
bad "$vdb2ts" truncated.vdb truncated.vdb out.ts
bad "$vdb2ts" nosuch in.vdb out.ts --grids nosuch
bad "$vdb2ts" --tolerance in.vdb out.ts --tolerance abc
bad "$vdb2ts" --tolerance in.vdb out.ts --tolerance -0.01
bad "$vdb2ts" --tolerance in.vdb out.ts --tolerance nan
bad "$vdb2ts" --initial-cell in.vdb out.ts --initial-cell 3
bad "$vdb2ts" --fit-share in.vdb out.ts --fit-share 1.5
bad "$vdb2ts" --smoothing in.vdb out.ts --smoothing inf
bad "$vdb2ts" "memory limit of 1 MB" in.vdb out.ts --max-memory 1M
bad "$vdb2ts" --max-memory in.vdb out.ts --max-memory 10X
bad "$vdb2ts" --max-memory in.vdb out.ts --max-memory 0
bad "$vdb2ts" nodir in.vdb nodir/out.ts --max-iterations 1

# ts2vdb
bad "$ts2vdb" missing.ts missing.ts out.vdb
bad "$ts2vdb" random.bin random.bin out.vdb
bad "$ts2vdb" truncated.ts truncated.ts out.vdb
bad "$ts2vdb" flipped.ts flipped.ts out.vdb
bad "$ts2vdb" --scale model.ts out.vdb --scale 0
bad "$ts2vdb" --scale model.ts out.vdb --scale nan
bad "$ts2vdb" --voxel-size model.ts out.vdb --voxel-size inf
bad "$ts2vdb" --background-tolerance model.ts out.vdb --background-tolerance nan
bad "$ts2vdb" nosuch model.ts out.vdb --attributes nosuch
bad "$ts2vdb" missing.vdb model.ts out.vdb --like missing.vdb
bad "$ts2vdb" random.bin model.ts out.vdb --error-against random.bin

# tsrender
bad "$tsrender" missing.ts missing.ts out.exr -res 8x8
bad "$tsrender" truncated.ts truncated.ts out.exr -res 8x8
bad "$tsrender" flipped.ts flipped.ts out.exr -res 8x8
bad "$tsrender" res model.ts out.exr -res 0x0
bad "$tsrender" res model.ts out.exr -res 8x
bad "$tsrender" -absorb model.ts out.exr -res 8x8 --absorb 1,2
bad "$tsrender" -camera model.ts out.exr -res 8x8 --camera fisheye
bad "$tsrender" bad.transfer model.ts out.exr -res 8x8 --transfer bad.transfer
bad "$tsrender" res model.ts out.exr -res 100000x100000
bad "$tsrender" "memory limit of 64 GB" model.ts out.exr -res 65536x65536 --max-memory 64G
bad "$tsrender" "memory limit of 1 MB" model.ts out.exr -res 256x256 --max-memory 1M
bad "$tsrender" --max-memory model.ts out.exr -res 8x8 --max-memory -1G
bad "$tsrender" step model.ts out.exr -res 8x8 --step 0
bad "$tsrender" focal model.ts out.exr -res 8x8 --focal nan
bad "$tsrender" cutoff model.ts out.exr -res 8x8 --cutoff -1
bad "$tsrender" out.bmp model.ts out.bmp -res 8x8

# tsinfo
bad "$tsinfo" missing.ts missing.ts
bad "$tsinfo" truncated.ts truncated.ts
bad "$tsinfo" random.bin random.bin

# tsclassify
bad "$tsclassify" missing.vdb missing.vdb labels.vdb --feature "a:0.1:1:8,8,8"
bad "$tsclassify" truncated.vdb truncated.vdb labels.vdb --feature "a:0.1:1:8,8,8"
bad "$tsclassify" --feature in.vdb labels.vdb --feature "a:0.1"
bad "$tsclassify" --feature in.vdb labels.vdb --feature "a:0.1:1:8,8"

# vol2vdb
bad "$vol2vdb" missing.nhdr missing.nhdr out.vdb
bad "$vol2vdb" missing.raw nodata.nhdr out.vdb
bad "$vol2vdb" --dims vol.raw out.vdb --dims 16,16 --type uint8
bad "$vol2vdb" --type vol.raw out.vdb --dims 16,16,16 --type float128
bad "$vol2vdb" vol.raw vol.raw out.vdb --dims 32,32,32 --type uint8

# tssample
bad "$tssample" size out.vdb 0
bad "$tssample" size out.vdb abc
bad "$tssample" --voxel-size out.vdb 16 --voxel-size -1
echo "error exits: all tools refused bad input cleanly"
