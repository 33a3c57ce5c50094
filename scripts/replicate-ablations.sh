#!/usr/bin/env bash
# The small-scale replication of the paper's ablations on the synthetic LIBERO-shaped suites,
# through the coordinator's sweeps, then closed-loop evaluation of every trial.
#
#   scripts/replicate-ablations.sh OUT_DIR
#
# 1. `sgwam-dataset synth` writes a store of scripted demonstrations of all 40 tasks with the
#    simulator's geometry teacher as its teacher cache.
# 2. A coordinator (SQLite, local object store) and WORKERS workers start on loopback.
# 3. Three sweeps share one base job (the tiny SG-WAM, N_q = 8, lambda_geo = lambda_pred = 0.1,
#    same steps, batch, seed and store): the module ablation (geometry x world model, 4 trials,
#    the full SG-WAM among them), the token count (N_q in {1, 4, 16}; 8 is the full model) and
#    the null-action variant.
# 4. What each trial's action loss reads: `sgwam-trainer probe` scores its final checkpoint on
#    a held-out store (other layouts) with every input as recorded, with the images swapped
#    between samples, and with the instructions swapped.
# 5. Every trial's final checkpoint, and the full model's architecture with random weights (the
#    floor), run the four suites closed loop (`sgwam-policy eval`, held-out layouts).
# 6. scripts/replication_table.py writes OUT_DIR/replication.md: success and grasp rates with
#    Wilson intervals and episode counts, each trial's final losses and its probe.
#
# Settings (environment): BIN (release binaries, default target/release), DEVICE (cpu or
# cuda), STEPS (per trial, default 2000), BATCH (16), WORKERS (8: every trial at once),
# THREADS (libtorch threads a worker, default cores / WORKERS), EPISODES (store, 400),
# EVAL_EPISODES (per task, 5), EVAL_TASKS (per suite, 10), EVAL_MAX_STEPS (per episode, 400),
# EVAL_JOBS (evaluations at once, default cores / 4, at least 1; each gets cores / EVAL_JOBS
# libtorch threads; on the 2-core dev VM two evaluations at once got through 15x fewer tasks
# than one after the other), TRAIN_DEADLINE_S (give up waiting for the sweeps after this long,
# default none), PROBE (0: skip the probe), PROBE_EPISODES (held-out store, 40), PROBE_BATCHES
# (20, of BATCH samples), EVAL (0: stop after training and the probe, with OUT_DIR/variants.tsv
# naming every trial's final checkpoint, to evaluate elsewhere), SWEEPS (which sweeps, default
# "modules tokens null_action"; `conditioning` is the grid of what makes the small policy read
# its instruction: token-embedding scale x expert depth x interleaved self-attention, 8 trials),
# OVERRIDES (comma-separated key=value config overrides for every trial's base job, e.g.
# model.backbone.embedding_init_std=1.0), CHECKPOINT_EVERY (default STEPS; less keeps a
# checkpoint of trials that TRAIN_DEADLINE_S cancels), STORE (a store an earlier run wrote, with
# its synth output beside it as STORE.txt, reused instead of writing OUT_DIR/store), PROBE_JOBS
# (probes at once, default 1), NOISE_SCALE (the scale of the noise every probed and evaluated
# chunk is integrated from, `--noise-scale`; default the checkpoint's, 1 = sample, 0 = one
# deterministic chunk per observation).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/replicate-ablations.sh OUT_DIR}
bin=${BIN:-target/release}
device=${DEVICE:-cpu}
steps=${STEPS:-2000}
batch=${BATCH:-16}
workers=${WORKERS:-8}
cores=$(nproc)
threads=${THREADS:-$(((cores / workers) > 0 ? cores / workers : 1))}
episodes=${EPISODES:-400}
eval_episodes=${EVAL_EPISODES:-5}
eval_tasks=${EVAL_TASKS:-10}
eval_max_steps=${EVAL_MAX_STEPS:-400}
eval_jobs=${EVAL_JOBS:-$(((cores / 4) > 0 ? cores / 4 : 1))}
eval_threads=$(((cores / eval_jobs) > 0 ? cores / eval_jobs : 1))
deadline=${TRAIN_DEADLINE_S:-0}
run_eval=${EVAL:-1}
run_probe=${PROBE:-1}
probe_episodes=${PROBE_EPISODES:-40}
probe_batches=${PROBE_BATCHES:-20}
read -r -a sweeps <<<"${SWEEPS:-modules tokens null_action}"
checkpoint_every=${CHECKPOINT_EVERY:-$steps}
extra_overrides=${OVERRIDES:-}
probe_jobs=${PROBE_JOBS:-1}
noise_args=()
[ -n "${NOISE_SCALE:-}" ] && noise_args=(--noise-scale "$NOISE_SCALE")
mkdir -p "$out"
out=$(cd "$out" && pwd)
# A fresh job store and results each time (the store is rewritten too).
rm -rf "$out"/jobs.db* "$out/runs" "$out/sweeps" "$out/eval" "$out/probe" "$out/replicate.log"
log() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$out/replicate.log"; }

# teacher_cache DIR: the teacher cache's URL from the synth output DIR.txt beside a store.
teacher_cache() {
  local cache
  cache=$(sed -n 's/^teacher cache: \([^ ]*\) .*/\1/p' "$1.txt")
  [ -n "$cache" ] || { log "no teacher cache in the synth output $1.txt" >&2; exit 1; }
  echo "$cache"
}

# synth_store DIR EPISODES SEED: a store of scripted demonstrations at 128x128 with the
# simulator's geometry teacher; prints the teacher cache's URL.
synth_store() {
  "$bin/sgwam-dataset" synth --out "$1" --episodes "$2" --seed "$3" --image-size 128 \
    --geometry-teacher 64 --overwrite >"$1.txt"
  teacher_cache "$1"
}

if [ -n "${STORE:-}" ]; then
  store=$(cd "$STORE" && pwd)
  cache=$(teacher_cache "$STORE")
  log "store: $store (reused)"
else
  log "store: $episodes episodes, 128x128, simulator geometry teacher (64-d)"
  store=$out/store
  cache=$(synth_store "$store" "$episodes" 0)
fi

port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
grpc=127.0.0.1:$(port)
export SGWAM_ADDR=http://$grpc SGWAM_AUTH_TOKEN=replicate-$$
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
"$bin/sgwam-coordinator" --grpc-addr "$grpc" --http-addr 127.0.0.1:$(port) \
  --database-url "sqlite://$out/jobs.db?mode=rwc" --output-root "$out/runs" \
  >"$out/coordinator.log" 2>&1 &
pids+=($!)
for rank in $(seq 1 "$workers"); do
  "$bin/sgwam-worker" --coordinator "$SGWAM_ADDR" --device "$device" --threads "$threads" >"$out/worker-$rank.log" 2>&1 &
  pids+=($!)
done
until "$bin/sgwam" list >/dev/null 2>&1; do sleep 0.5; done
log "coordinator on $grpc, $workers workers ($device, $threads threads each)"

# One base job for every trial.
base() {
  cat <<EOF
base:
  name: $1
  world_size: 1
  device: $device
  checkpoint_every: $checkpoint_every
  dataset_url: $store
  teacher_cache_url: $cache
  training:
    backbone_preset: tiny
    n_dynamics_tokens: 8
    geometry_enabled: true
    world_model_enabled: true
    null_actions: false
    lambda_geo: 0.1
    lambda_pred: 0.1
    lr_vlm: 3.0e-4
    lr_modules: 5.0e-4
    lr_action_expert: 1.0e-3
    warmup_steps: $((steps / 20 > 0 ? steps / 20 : 1))
    total_steps: $steps
    batch_size: $batch
    seed: 0
  overrides:
    model.geometry.teacher_dim: "64"
    data.image_size: "128"
    data.threads: "2"
EOF
  local pair pairs
  IFS=, read -r -a pairs <<<"$extra_overrides"
  for pair in "${pairs[@]}"; do
    [ -n "$pair" ] && printf '    %s: "%s"\n' "${pair%%=*}" "${pair#*=}"
  done
  return 0
}
mkdir -p "$out/sweeps"
sweep_file() { # name, concurrency, parameters (YAML lines)
  {
    printf 'name: %s\nmethod: grid\nparameters:\n%s\nmax_concurrent_trials: %s\n' "$1" "$3" "$2"
    printf 'objective_metric: loss/act\nobjective_goal: minimize\n'
    base "replication-$1"
  } >"$out/sweeps/$1.yaml"
}
sweep_file modules 4 '  - path: geometry_enabled
    values: [false, true]
  - path: world_model_enabled
    values: [false, true]'
sweep_file tokens 3 '  - path: n_dynamics_tokens
    values: [1, 4, 16]'
sweep_file null_action 1 '  - path: null_actions
    values: [true]'
sweep_file conditioning 8 '  - path: model.backbone.embedding_init_std
    values: [0.02, 1.0]
  - path: model.action_expert.depth
    values: [2, 4]
  - path: model.action_expert.interleave_self_attention
    values: [true, false]'

ids=()
for name in "${sweeps[@]}"; do
  "$bin/sgwam" sweep submit "$out/sweeps/$name.yaml" | tee "$out/sweeps/$name.submitted"
  ids+=("$(sed -n 's/^submitted sweep \([^ ]*\) .*/\1/p' "$out/sweeps/$name.submitted")")
done
log "sweeps ${ids[*]}: $steps steps each, batch $batch"
started=$(date +%s)
while "$bin/sgwam" sweep list | awk 'NR > 1 && $3 == "running" {found = 1} END {exit !found}'; do
  if [ "$deadline" -gt 0 ] && [ $(($(date +%s) - started)) -gt "$deadline" ]; then
    log "sweeps still running after ${deadline}s: cancelling"
    for id in "${ids[@]}"; do "$bin/sgwam" sweep cancel "$id" >/dev/null || true; done
    break
  fi
  sleep 5
done
log "sweeps ended after $(($(date +%s) - started)) s"
for i in "${!ids[@]}"; do
  "$bin/sgwam" sweep show "${ids[$i]}" >"$out/sweeps/${sweeps[$i]}.txt"
  "$bin/sgwam" sweep export "${ids[$i]}" >"$out/sweeps/${sweeps[$i]}.csv"
done
kill "${pids[@]}" 2>/dev/null || true
wait "${pids[@]}" 2>/dev/null || true
pids=()
python3 scripts/replication_table.py variants "$out" >"$out/variants.tsv"

# The probe: a held-out store of other layouts (another seed), with its own teacher cache.
if [ "$run_probe" != 0 ]; then
  log "probe: held-out store of $probe_episodes episodes, $probe_batches batches a trial"
  held_cache=$(synth_store "$out/held-out" "$probe_episodes" 1)
  mkdir -p "$out/probe"
  probing=0
  while IFS=$'\t' read -r name job checkpoint; do
    [ -n "$checkpoint" ] || continue
    { "$bin/sgwam-trainer" probe --checkpoint "$checkpoint" --store "$out/held-out" \
      --teacher-cache "$held_cache" --batches "$probe_batches" --batch-size "$batch" \
      --device "$device" "${noise_args[@]}" --json-out "$out/probe/$name.json" </dev/null >"$out/probe/$name.txt" 2>&1 ||
      log "probe $name (job $job) failed"; } &
    probing=$((probing + 1))
    if [ "$probing" -ge "$probe_jobs" ]; then wait -n; probing=$((probing - 1)); fi
  done < <(tail -n +2 "$out/variants.tsv")
  wait
fi
if [ "$run_eval" = 0 ]; then
  log "trained; evaluation left to the caller (EVAL=0)"
  exit 0
fi

# Closed-loop evaluation: every trial, then the random-weight floor of the full model.
mkdir -p "$out/eval"
running=0
evaluate() { # name, checkpoint, extra args...
  local name=$1 checkpoint=$2
  shift 2
  OMP_NUM_THREADS=$eval_threads "$bin/sgwam-policy" eval "$checkpoint" --device "$device" --episodes-per-task "$eval_episodes" \
    --tasks-per-suite "$eval_tasks" --max-steps "$eval_max_steps" "${noise_args[@]}" --out "$out/eval/$name" "$@" >"$out/eval/$name.txt" 2>&1 || log "eval $name failed"
}
# The floor is the full model's architecture: the SG-WAM trial's, else (a run without the
# module sweep) the first trial's; in the conditioning sweep that is the base job itself.
full=""
while IFS=$'\t' read -r name job checkpoint; do
  if [ "$name" = "SG-WAM" ] || [ -z "$full" ]; then full=$checkpoint; fi
  [ -n "$checkpoint" ] || { log "$name (job $job): no checkpoint"; continue; }
  evaluate "$name" "$checkpoint" &
  running=$((running + 1))
  if [ "$running" -ge "$eval_jobs" ]; then wait -n; running=$((running - 1)); fi
done < <(tail -n +2 "$out/variants.tsv")
[ -n "$full" ] && evaluate random "$full" --random-weights &
wait
log "evaluation done"
python3 scripts/replication_table.py table "$out" >"$out/replication.md"
cat "$out/replication.md"
