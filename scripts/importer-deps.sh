#!/usr/bin/env bash
# Installs the Debian packages the dataset importers build against, when missing.
#
#   scripts/importer-deps.sh          # every importer feature's
#   scripts/importer-deps.sh hdf5     # only what the default build needs
#
# hdf5: libhdf5 for `import-libero` (LIBERO raw HDF5), on by default in the `sgwam-dataset` command,
# so the set-up installs it. video: FFmpeg's libraries and clang (bindgen) for
# `import-lerobot-video` (AV1 through libdav1d, H.264), and the `ffmpeg` program that the
# LeRobot test fixtures (tests/python/make_lerobot.py) encode their videos with (CI machines
# were seen with the libraries but without the program). Needs root to install.
set -euo pipefail
hdf5=(pkg-config libhdf5-dev)
video=(libavcodec-dev libavformat-dev libavutil-dev libswscale-dev clang ffmpeg)
case "${1:-all}" in
  hdf5) packages=("${hdf5[@]}") ;;
  all) packages=("${hdf5[@]}" "${video[@]}") ;;
  *) echo "importer-deps: unknown group '$1' (hdf5 or nothing for all)" >&2; exit 2 ;;
esac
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
