#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# No tool writes over its own input: an output that is the same file as an input (the same
# string, ./ and dir/.. spellings, a symbolic link, a hard link) or as another output is refused
# before any work with one line naming both, exit 2, and the input left byte for byte as it was.
set -euo pipefail
source "$(dirname "$0")/common.sh"
vdb2ts=$1 ts2vdb=$2 vol2vdb=$3 tsclassify=$4 tsrender=$5 tssample=$6
work=$(mktemp -d)
logs=$(mktemp -d)
trap 'rm -rf "$work" "$logs"' EXIT
cd "$work"
mkdir sub

"$tssample" in.vdb 16
"$vdb2ts" in.vdb model.ts --max-iterations 1 >/dev/null
head -c 4096 /dev/urandom > vol.raw
printf 'NRRD0004\ntype: uint8\ndimension: 3\nsizes: 16 16 16\nencoding: raw\ndata file: vol.raw\n' > vol.nhdr

# refuse TOOL INPUT ARGS...: ARGS must be refused with "same file", INPUT unchanged, and no
# file appearing in the folder.
refuse() {
  local tool=$1 input=$2; shift 2
  local before after listing
  before=$(sha256sum "$input" | cut -d' ' -f1)
  listing=$(ls -A . sub)
  set +e
  "$tool" "$@" >"$logs/out" 2>"$logs/err"
  local rc=$?
  set -e
  local what
  what="$(basename "$tool") $*"
  [ $rc -eq 2 ] || fail "$what exited $rc, expected 2: $(cat "$logs/err")"
  [ "$(wc -l < "$logs/err")" -eq 1 ] || fail "$what: $(wc -l < "$logs/err") error lines: $(cat "$logs/err")"
  grep -q "same file" "$logs/err" || fail "$what: $(cat "$logs/err")"
  after=$(sha256sum "$input" | cut -d' ' -f1)
  [ "$before" = "$after" ] || fail "$what modified $input"
  [ "$listing" = "$(ls -A . sub)" ] || fail "$what left files behind: $(ls -A . sub)"
}

ln -s in.vdb link.vdb
ln in.vdb hard.vdb
ln -s model.ts link.ts
for spelling in in.vdb ./in.vdb sub/../in.vdb "$work/in.vdb" link.vdb hard.vdb; do
  refuse "$vdb2ts" in.vdb in.vdb "$spelling"
  refuse "$vdb2ts" in.vdb in.vdb out.ts --error-grid "$spelling"
  refuse "$vdb2ts" in.vdb in.vdb out.ts --stats "$spelling"
  refuse "$ts2vdb" in.vdb model.ts "$spelling" --like in.vdb
  refuse "$ts2vdb" in.vdb model.ts "$spelling" --error-against in.vdb
  refuse "$tsclassify" in.vdb in.vdb "$spelling" --feature "a:0.1:1:8,8,8"
done
for spelling in model.ts ./model.ts link.ts "$work/model.ts"; do
  refuse "$ts2vdb" model.ts model.ts "$spelling"
  refuse "$tsrender" model.ts model.ts "$spelling" -res 8x8
  refuse "$tsrender" model.ts model.ts out.exr -res 8x8 --stats "$spelling"
done
refuse "$tsrender" in.vdb model.ts "$work/sub/../in.vdb" -res 8x8 --labels in.vdb
# two outputs on one path
refuse "$vdb2ts" in.vdb in.vdb out.ts --error-grid ./out.ts
refuse "$vdb2ts" in.vdb in.vdb out.ts --stats sub/../out.ts
[ ! -e out.ts ] || fail "vdb2ts wrote out.ts although its outputs collided"
# vol2vdb: the volume, and the data file of a detached NRRD header
refuse "$vol2vdb" vol.raw vol.raw ./vol.raw --dims 16,16,16 --type uint8
refuse "$vol2vdb" vol.nhdr vol.nhdr vol.nhdr
refuse "$vol2vdb" vol.raw vol.nhdr vol.raw

# the checks do not get in the way of ordinary use
"$vdb2ts" in.vdb out.ts --max-iterations 1 --stats out.json >/dev/null
"$ts2vdb" out.ts out.vdb --like in.vdb >/dev/null
"$vol2vdb" vol.nhdr vol.vdb
echo "same-file refusals: ok"
