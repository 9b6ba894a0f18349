#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# tsrender on fitted models: outputs (EXR with Z and header attributes, PNG, PPM, stats),
# -cpus 1 vs 2 and --crop tiles against the full frame, adaptive vs uniform sampling, the
# vdb_render look against vdb_render itself, and every kind of bad input.
set -euo pipefail
source "$(dirname "$0")/common.sh"
tsrender=$1
vdb2ts=$2
tssample=$3
exrdiff=$4
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"

field() { # field NAME FILE: a number from the tool's JSON
  /usr/bin/python3 -c "import json,sys; print(json.load(open(sys.argv[2]))[sys.argv[1]])" "$1" "$2"
}
diffval() { # diffval KEY A B: one figure from exrdiff
  "$exrdiff" "$2" "$3" | tr ' ' '\n' | grep -A1 -x "$1" | tail -1
}

# --- a fitted colour + opacity model
"$tssample" het.vdb 24 >/dev/null
"$vdb2ts" het.vdb het.ts >/dev/null 2>&1
cp het.ts het.orig
cam=(-res 96x72 -translate 55,45,60)

"$tsrender" het.ts full.exr "${cam[@]}" --stats full.json --aov samples,transmittance
cmp -s het.ts het.orig || fail "tsrender modified its input"
[ "$(field shading full.json)" = emission ] || fail "a colour + opacity model should render by emission"
[ "$(field rays full.json)" -eq $((96 * 72)) ] || fail "rays != pixels"
grep -aq "tsvdb/commandLine" full.exr || fail "EXR lacks the command line attribute"
grep -aq "tsvdb/modelCrc32" full.exr || fail "EXR lacks the model checksum attribute"
for ch in Z samples transmittance; do grep -aq "$ch" full.exr || fail "EXR lacks channel $ch"; done
ls -a | grep -q '\.tmp\.' && fail "temporary file left behind"

# previews
"$tsrender" het.ts prev.png "${cam[@]}"
[ "$(head -c 8 prev.png | od -An -tx1 | tr -d ' \n')" = 89504e470d0a1a0a ] || fail "not a PNG"
"$tsrender" het.ts prev.ppm "${cam[@]}"
[ "$(head -c 2 prev.ppm)" = P6 ] || fail "not a binary PPM"
[ "$(stat -c %s prev.ppm)" -eq $((96 * 72 * 3 + 13)) ] || fail "PPM size"

# threads: identical pixels
"$tsrender" het.ts c1.exr "${cam[@]}" -cpus 1
"$tsrender" het.ts c2.exr "${cam[@]}" -cpus 2
[ "$(diffval maxdiff c1.exr c2.exr)" = 0 ] || fail "-cpus 1 and -cpus 2 differ"

# crop tiles equal the full frame
for crop in 0,47,0,35 48,95,0,35 0,47,36,71 48,95,36,71; do
  "$tsrender" het.ts tile.exr "${cam[@]}" --crop $crop
  [ "$(diffval maxdiff tile.exr full.exr)" = 0 ] || fail "crop $crop differs from the full frame"
  [ "$(diffval pixels tile.exr full.exr)" -eq $((48 * 36)) ] || fail "crop $crop: wrong data window"
done

# adaptive sampling (tau0 = 1) against uniform at tau2 = 0.1: PSNR >= 40 dB, >= 25% fewer samples
"$tsrender" het.ts uni.exr "${cam[@]}" --sampling uniform -step 0.1 --stats uni.json
"$tsrender" het.ts ada.exr "${cam[@]}" --sampling adaptive -step 1 --stats ada.json
su=$(field samples uni.json); sa=$(field samples ada.json)
p=$(diffval psnr_rgb uni.exr ada.exr)
echo "adaptive: $sa samples vs uniform $su, PSNR $p dB"
awk -v a="$sa" -v u="$su" 'BEGIN { exit !(a <= 0.75 * u) }' || fail "adaptive used $sa samples vs $su"
awk -v p="$p" 'BEGIN { exit !(p >= 40) }' || fail "adaptive vs uniform PSNR $p < 40 dB"

# --- the vdb_render look on a fog sphere, against vdb_render on the source
vdb_tool -sphere d=32 r=1 -ls2fog -write fog.vdb >/dev/null 2>&1
"$vdb2ts" fog.vdb fog.ts >/dev/null 2>&1
vdb_render fog.vdb vr.exr -translate 0,0,3 -res 160x90 >/dev/null
"$tsrender" fog.ts ts.exr -translate 0,0,3 -res 160x90 --stats fog.json
[ "$(field shading fog.json)" = scatter ] || fail "a single scalar should render in vdb_render's look"
p=$(diffval psnr_rgb vr.exr ts.exr)
echo "fog sphere d=32 against vdb_render: PSNR $p dB"
awk -v p="$p" 'BEGIN { exit !(p >= 28) }' || fail "vdb_render look: PSNR $p < 28 dB"

# --- bad input: one line, non-zero exit, no output
expect_error "$tsrender" "missing.ts" missing.ts out.exr
printf 'not a model' > junk.ts
expect_error "$tsrender" "junk.ts" junk.ts out.exr
head -c 1000 het.ts > cut.ts
expect_error "$tsrender" "cut.ts" cut.ts out.exr
expect_error "$tsrender" "nope" het.ts out.exr -name nope
expect_error "$tsrender" "-res" het.ts out.exr -res 0x10
expect_error "$tsrender" "-camera" het.ts out.exr -camera fisheye
expect_error "$tsrender" "-compression" het.ts out.exr -compression lzw
expect_error "$tsrender" "step" het.ts out.exr -step -1
expect_error "$tsrender" "--sampling" het.ts out.exr --sampling random
expect_error "$tsrender" "--crop" het.ts out.exr -res 10x10 --crop 0,10,0,5
expect_error "$tsrender" "-translate" het.ts out.exr -translate 1,x,2
# vectors: one number for all three or exactly three
for bad in "-translate 0,0" "-rotate 1,2,3,4" "-up 0,1" "-lookat 1,2" "-absorb 0.1,0.2" "-scatter 1,2,3,4"; do
  set -- $bad
  expect_error "$tsrender" "$1: expected X,Y,Z" het.ts out.exr "$1" "$2"
  [ ! -e out.exr ] || fail "tsrender wrote an image after '$bad'"
done
expect_error "$tsrender" "transfer" het.ts out.exr --transfer "0:1,1,1"
expect_error "$tsrender" "unsupported image format" het.ts out.jpg
expect_error "$tsrender" "-lookat or -rotate" het.ts out.exr -lookat 0,0,0 -rotate 0,1,0
expect_error "$tsrender" "no-such-dir" het.ts no-such-dir/out.exr
[ -e out.exr ] && fail "an output was written for bad input"
ls -a | grep -q '\.tmp\.' && fail "temporary file left behind"

# surface shading: the 0.5 isosurface of the opacity, lit with the model's normals (their
# accuracy is tested against a closed-form sphere in TestApi), normals as EXR channels
"$tsrender" het.ts surf.exr "${cam[@]}" --shading surface --isovalue 0.5 --aov normal --stats surf.json
[ "$(field shading surf.json)" = surface ] || fail "--shading surface was not used"
for ch in N.x N.y N.z; do grep -aq "$ch" surf.exr || fail "the surface EXR lacks channel $ch"; done
expect_error "$tsrender" "needs --shading surface" het.ts out.exr --aov normal
expect_error "$tsrender" "expected auto, emission" het.ts out.exr --shading toon
[ -e out.exr ] && fail "an output was written for bad input"

# --autoframe: the whole model in view, from vdb_render's default camera position
"$tsrender" het.ts framed.ppm -res 64x48 --autoframe
/usr/bin/python3 - framed.ppm <<'PY' || fail "--autoframe did not frame the model"
import sys
data = open(sys.argv[1], "rb").read()
parts = data.split(maxsplit=4)  # P6 W H MAX pixels
w, h, px = int(parts[1]), int(parts[2]), parts[4]
at = lambda x, y: px[3 * (y * w + x): 3 * (y * w + x) + 3]
border = [at(x, 0) for x in range(w)] + [at(x, h - 1) for x in range(w)] + [at(0, y) for y in range(h)] + [at(w - 1, y) for y in range(h)]
assert all(p == b"\0\0\0" for p in border), "the model touches the border"
assert any(c > 0 for c in at(w // 2, h // 2)), "nothing at the centre"
PY

# help and version
"$tsrender" -h > help.txt; grep -q -- "-translate" help.txt || fail "-h lacks vdb_render's flags"
"$tsrender" --version | grep -q "tsrender" || fail "--version"
echo "tsrender CLI tests passed"
