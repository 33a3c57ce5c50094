#!/usr/bin/env bash
# Set-up for a fresh machine that reaches only the package registries.
#
# 1. Creates the project's own Python environment in .venv with the exact libtorch the
#    Rust crates link (torch 2.11.0, the release tch 0.24.0 is built for) and the Python
#    packages the parity tests use (transformers is the Qwen3.5 reference); for the tests
#    (not the demo set-up), Azurite from npm into .venv/azurite.
# 2. Installs Debian's libhdf5 when it is missing (the LIBERO importer is in the default
#    build; scripts/importer-deps.sh, root).
# 3. Builds the workspace's binaries (debug profile), what every command runs; the test
#    command builds the tests themselves. `scripts/setup.sh demo` builds only the four the
#    demo runs (sgwam, sgwam-coordinator, sgwam-worker, sgwam-dataset), without the cloud
#    object stores' HTTP stack that the test build links.
#
# Idempotent: a second run only checks versions and rebuilds what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
scope=${1:-all}
case "$scope" in
  all) build=(--workspace --bins) ;;
  demo) build=(-p sgwam-cli -p sgwam-coordinator -p sgwam-worker -p sgwam-dataset-cli) ;;
  *) echo "setup: unknown build '$scope' (all or demo)" >&2; exit 2 ;;
esac

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --no-cache-dir --upgrade pip
.venv/bin/python -m pip install --quiet --no-cache-dir -r scripts/requirements.txt

torch_version=$(.venv/bin/python -c 'import torch; print(torch.__version__)')
case "$torch_version" in
  2.11.0*) ;;
  *) echo "setup: .venv has torch $torch_version, tch 0.24.0 needs 2.11.0" >&2; exit 1 ;;
esac
# torch-sys finds libtorch through LIBTORCH=.venv/torch (.cargo/config.toml): point it at the
# torch package of this environment, wherever its site-packages are.
torch_dir=$(.venv/bin/python -c 'import os, torch; print(os.path.dirname(torch.__file__))')
ln -sfn "$torch_dir" .venv/torch
# The NCCL collective (cudarc) opens `libnccl.so`; the torch wheel ships `libnccl.so.2`.
nccl_lib=$(.venv/bin/python -c 'import os, nvidia.nccl as n; print(os.path.join(list(n.__path__)[0], "lib", "libnccl.so.2"))' 2>/dev/null || true)
if [ -n "$nccl_lib" ] && [ -e "$nccl_lib" ]; then
  mkdir -p .venv/nccl
  ln -sfn "$nccl_lib" .venv/nccl/libnccl.so
fi
echo "setup: .venv ready (torch $torch_version at $torch_dir)"
# The object-store tests run a local Azure Blob Storage emulator (tests/src/azure.rs); the
# S3 server is moto's, from requirements.txt.
azurite_version=3.35.0
if [ "$scope" = all ] && [ "$(cat .venv/azurite/version 2>/dev/null)" != "$azurite_version" ]; then
  if ! command -v npm >/dev/null; then
    [ "$(id -u)" -eq 0 ] || { echo "setup: the tests need npm (Node.js) for Azurite; installing it needs root" >&2; exit 1; }
    echo "setup: installing Debian's nodejs and npm (apt-get)" >&2
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends nodejs npm >/dev/null
  fi
  npm install --prefix .venv/azurite --no-audit --no-fund --silent "azurite@$azurite_version"
  echo "$azurite_version" >.venv/azurite/version
fi

scripts/importer-deps.sh hdf5
cargo build "${build[@]}"
echo "setup: binaries built ($scope)"
