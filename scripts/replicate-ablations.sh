#!/usr/bin/env bash
# The small-scale replication of the paper's ablations on the synthetic LIBERO-shaped suites:
# `sgwam replicate examples/replication/ablations.yaml` (stores, a local cluster running the
# spec's sweeps, a probe and a closed-loop evaluation of every trial; `sgwam replicate --help`),
# then scripts/replication_table.py writes OUT_DIR/replication.md.
#
#   scripts/replicate-ablations.sh OUT_DIR
#
# Settings (environment), each passed to the flag of the same name: BIN (the binaries,
# default target/release), DEVICE (cpu or cuda), STEPS (per trial, default 2000), BATCH (16),
# WORKERS (8: every trial at once), THREADS (libtorch threads a worker, default cores /
# WORKERS), EPISODES (store, 400), EVAL_EPISODES (per task, 5), EVAL_TASKS (per suite, 10),
# EVAL_MAX_STEPS (per episode, 400), EVAL_JOBS (evaluations at once, default cores / 4),
# TRAIN_DEADLINE_S (cancel the sweeps after this long, default none), PROBE (0: skip the
# probe), PROBE_EPISODES (held-out store, 40), PROBE_BATCHES (20), PROBE_JOBS (1), EVAL (0: stop
# after training and the probe; OUT_DIR/variants.tsv names every trial's final checkpoint),
# SWEEPS (space-separated, default the spec's: modules tokens null_action; `conditioning` is
# the grid of what makes the small policy read its instruction), OVERRIDES (comma-separated
# key=value config overrides for every trial), CHECKPOINT_EVERY (default STEPS), STORE (a store
# an earlier run wrote, with its synth document beside it as STORE.json), NOISE_SCALE (the noise
# scale of every probed and evaluated chunk; default the checkpoint's). SPEC (default
# examples/replication/ablations.yaml) names the spec.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/replicate-ablations.sh OUT_DIR}
bin=${BIN:-target/release}
args=(--out "$out" --bin "$bin" --device "${DEVICE:-cpu}" --steps "${STEPS:-2000}"
  --batch "${BATCH:-16}" --workers "${WORKERS:-8}" --episodes "${EPISODES:-400}"
  --eval-episodes "${EVAL_EPISODES:-5}" --eval-tasks "${EVAL_TASKS:-10}"
  --eval-max-steps "${EVAL_MAX_STEPS:-400}" --probe-episodes "${PROBE_EPISODES:-40}"
  --probe-batches "${PROBE_BATCHES:-20}" --probe-jobs "${PROBE_JOBS:-1}")
[ -n "${THREADS:-}" ] && args+=(--threads "$THREADS")
[ -n "${EVAL_JOBS:-}" ] && args+=(--eval-jobs "$EVAL_JOBS")
[ "${TRAIN_DEADLINE_S:-0}" -gt 0 ] && args+=(--train-deadline "$TRAIN_DEADLINE_S")
[ "${PROBE:-1}" = 0 ] && args+=(--no-probe)
[ "${EVAL:-1}" = 0 ] && args+=(--no-eval)
[ -n "${SWEEPS:-}" ] && args+=(--sweeps "$(echo "$SWEEPS" | tr -s ' ' ',')")
[ -n "${CHECKPOINT_EVERY:-}" ] && args+=(--checkpoint-every "$CHECKPOINT_EVERY")
[ -n "${STORE:-}" ] && args+=(--store "$STORE")
[ -n "${NOISE_SCALE:-}" ] && args+=(--noise-scale "$NOISE_SCALE")
IFS=, read -r -a overrides <<<"${OVERRIDES:-}"
for pair in "${overrides[@]}"; do
  [ -n "$pair" ] && args+=(--set "$pair")
done
"$bin/sgwam" replicate "${SPEC:-examples/replication/ablations.yaml}" "${args[@]}"
if [ "${EVAL:-1}" != 0 ]; then
  python3 scripts/replication_table.py "$out" >"$out/replication.md"
  cat "$out/replication.md"
fi
