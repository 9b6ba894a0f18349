#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Installs every system package tsvdb needs to build, test and benchmark (Debian 12).
# Idempotent and quiet unless something fails. Run as root (or with sudo available).
set -euo pipefail

PKGS=(
  build-essential cmake ninja-build pkg-config
  libopenvdb-dev libboost-iostreams-dev libopenvdb-tools
  libembree-dev libopenexr-dev libeigen3-dev libtbb-dev
  libgtest-dev libcli11-dev zlib1g-dev libpng-dev
  python3-openvdb libzstd-dev
  pybind11-dev python3-dev python3-numpy python3-pytest python3-venv
)

missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done

if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

log=$(mktemp)
trap 'rm -f "$log"' EXIT
export DEBIAN_FRONTEND=noninteractive
if ! { $SUDO apt-get update -q && \
       $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"; } >"$log" 2>&1; then
  cat "$log" >&2
  echo "setup.sh: installing ${missing[*]} failed" >&2
  exit 1
fi
