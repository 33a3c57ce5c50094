#!/usr/bin/env bash
# Runs every test of the workspace. Works on a fresh clone: it runs the set-up first (idempotent),
# so the project's .venv (libtorch and the reference Python packages) is in place, and starts a
# throwaway Postgres for the job-store conformance suite.
set -euo pipefail
cd "$(dirname "$0")/.."
# A CI run builds once from a clean clone: incremental state would only take disk.
if [[ -n "${CI:-}" ]]; then
  export CARGO_INCREMENTAL=0
fi
scripts/setup.sh
# The dashboard's browser test drives Debian's chromium (installed only when missing).
scripts/install-chromium.sh
cargo fmt --all -- --check
# Lints are errors: every crate and target, the tests included.
cargo clippy --workspace --all-targets -- -D warnings
# deploy/: every kustomize overlay rendered and schema-validated, the Dockerfiles linted.
scripts/check-deploy.sh
# The cluster tests spawn the real binaries: build them all first.
cargo build --workspace --bins
scripts/with-postgres.sh cargo nextest run --workspace --no-fail-fast
# LIBERO's importer is in the default build (the run above tests it); LeRobot's parquet and
# video features link FFmpeg and are tested on their own.
scripts/importer-deps.sh
cargo nextest run -p sgwam-dataset --features import-lerobot-video --no-fail-fast -E 'test(/lerobot/)'
# The PyTorch reference of the GPU benchmark, on its tiny config.
.venv/bin/python bench/pytorch_reference/test_sgwam_step.py
# The LIBERO client against a fake PolicyService (LIBERO itself is not installed here).
.venv/bin/python scripts/libero_client/test_libero_client.py
