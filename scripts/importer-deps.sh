#!/usr/bin/env bash
# Installs the Debian packages the dataset importers' features build against, when missing:
# libhdf5 for `import-libero` (LIBERO raw HDF5), FFmpeg's libraries and clang (bindgen) for
# `import-lerobot-video` (AV1 through libdav1d, H.264), and the `ffmpeg` program that the
# LeRobot test fixtures (tests/python/make_lerobot.py) encode their videos with. Needs root.
# CI machines were seen with the libraries but without the program.
set -euo pipefail
packages=(pkg-config libhdf5-dev libavcodec-dev libavformat-dev libavutil-dev libswscale-dev clang ffmpeg)
missing=()
for package in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$package")
  fi
done
if [[ ${#missing[@]} -eq 0 ]]; then
  exit 0
fi
if [[ $(id -u) -ne 0 ]]; then
  echo "importer-deps: missing ${missing[*]} and installing them needs root" >&2
  exit 1
fi
echo "importer-deps: installing ${missing[*]} (apt-get)" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
