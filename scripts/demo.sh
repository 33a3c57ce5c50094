#!/usr/bin/env bash
# The main job on embedded defaults: `sgwam demo` writes a synthetic store and the cached
# features of a random-weight VGGT teacher, starts a coordinator (SQLite, local object store)
# and two CPU workers on loopback and trains the small SG-WAM on the store across them; it
# prints where the loss curves and checkpoints are.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh demo
exec target/debug/sgwam demo "$@"
