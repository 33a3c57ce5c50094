#!/usr/bin/env bash
# One long training of the full small SG-WAM in one time-limited call, then its probe and its
# closed-loop evaluation on the same machine: does more optimisation teach the policy where to
# go? (docs/replication.md: after 2000 CPU steps its horizontal chunk error is a
# constant chunk's.)
#
#   scripts/gpu-long-run.sh BIN_DIR WORK_DIR LIMIT_S
#
# 1. Writes a training store (EPISODES, default 800, seed 0) and a held-out store (HELD_EPISODES,
#    80, seed 7) with the simulator's geometry teacher.
# 2. Times CAL_STEPS (60) training steps, then trains the small SG-WAM config (tiny backbone,
#    unit-scale token embeddings, expert 128 x 4, tau ~ Beta(1.5, 1), N_q = 8,
#    lambda_geo = lambda_pred = 0.1; batch BATCH, default 64) for as many steps as fit in
#    LIMIT_S less RESERVE_S (180), rounded down to ROUND (100) and at least MIN_STEPS (200).
# 3. Probes the final checkpoint on the held-out store at noise scales 0 and 1, and evaluates it
#    (EVAL_EPISODES per task, default 2, EVAL_MAX_STEPS 400) and its random-weight floor at each
#    scale of EVAL_NOISES (default 0).
# Everything is packed as PACK_TO/trained.tar.gz after training, replaced by
# PACK_TO/long.tar.gz at the end, so a call cut short still returns its training.
# DEVICE (cuda) picks the device; the toy settings in
# tests/tests/integration/gpu_long_run_script.rs run it on CPU.
set -uo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin=$(cd "${1:?usage: BIN_DIR WORK_DIR LIMIT_S}" && pwd)
work=${2:?work dir}
limit=${3:?time limit in seconds}
mkdir -p "$work" && work=$(cd "$work" && pwd)
device=${DEVICE:-cuda}
batch=${BATCH:-64}
t0=$(date +%s)
elapsed() { echo $(($(date +%s) - t0)); }
log() { echo "[$(elapsed)s] $*" | tee -a "$work/log.txt"; }
torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null)
[ -n "$torch_lib" ] && export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
pack() { # name
  [ -n "${PACK_TO:-}" ] || return 0
  mkdir -p "$work/pack"
  cp "$work"/*.txt "$work"/*.json "$work"/*.log "$work/pack/" 2>/dev/null
  [ -f "$work/run/config.yaml" ] && cp "$work/run/config.yaml" "$work/pack/run.yaml"
  [ -f "$work/run/metrics.jsonl" ] && cp "$work/run/metrics.jsonl" "$work/pack/"
  tar -czf "$PACK_TO/$1.tar.gz" -C "$work" pack
}
# The teacher cache of a store, from the document `sgwam-dataset synth --json` wrote.
cache_of() { python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["teacher_cache"] or "")' "$1" 2>/dev/null; }

"$bin/sgwam-dataset" synth --out "$work/store" --episodes "${EPISODES:-800}" --seed 0 --image-size 128 \
  --geometry-teacher 64 --json >"$work/synth.json" 2>"$work/synth.txt" &
"$bin/sgwam-dataset" synth --out "$work/held" --episodes "${HELD_EPISODES:-80}" --seed 7 --image-size 128 \
  --geometry-teacher 64 --threads 4 --json >"$work/held.json" 2>"$work/held.txt" &
wait
cache=$(cache_of "$work/synth.json")
held_cache=$(cache_of "$work/held.json")
[ -n "$cache" ] && [ -n "$held_cache" ] || { log "synth failed"; pack long; exit 1; }
log "stores written"

# train STEPS WARMUP OUT [TIMEOUT_S]: the committed config (examples/long-run/sgwam_small.yaml)
# with this run's length, batch, store and teacher cache (the resolved one is OUT/config.yaml).
train() {
  timeout "${4:-0}" "$bin/sgwam-trainer" train --config "$root/examples/long-run/sgwam_small.yaml" \
    --out "$3" --device "$device" \
    --set "train.total_steps=$1" --set "train.checkpoint_every=$1" --set "optim.warmup_steps=$2" \
    --set "train.batch_size=$batch" --set "data.url=$work/store" --set "data.teacher_cache=$cache"
}

calibration=${CAL_STEPS:-60}
started=$(date +%s)
train "$calibration" 1 "$work/calibration" >"$work/calibration.log" 2>&1
rc=$?
took=$(($(date +%s) - started))
log "calibration: $calibration steps at batch $batch in ${took}s (rc $rc)"
[ "$rc" = 0 ] || { pack long; exit 1; }
train_s=$((limit - $(elapsed) - ${RESERVE_S:-180}))
round=${ROUND:-100}
steps=$((calibration * train_s / (took > 0 ? took : 1) / round * round))
if [ "$steps" -lt "${MIN_STEPS:-200}" ]; then
  log "only $steps steps fit: not training"
  pack long
  exit 0
fi
log "training $steps steps for ~${train_s}s"
train "$steps" $((steps / 20 > 0 ? steps / 20 : 1)) "$work/run" $((train_s + 60)) >"$work/run.log" 2>&1
log "trained (rc $?)"
pack trained
checkpoint=$(ls -d "$work"/run/checkpoints/step-* 2>/dev/null | tail -1)
[ -n "$checkpoint" ] || { log "no checkpoint"; exit 1; }

left() { local s=$((limit - $(elapsed) - 25)); echo $((s > 30 ? s : 30)); }
for scale in 0 1; do
  "$bin/sgwam-trainer" probe --checkpoint "$checkpoint" --store "$work/held" --teacher-cache "$held_cache" \
    --batches "${PROBE_BATCHES:-10}" --batch-size 16 --device "$device" --noise-scale "$scale" \
    --json-out "$work/probe-noise-$scale.json" >"$work/probe-noise-$scale.txt" 2>&1 &
done
evaluate() { # name, noise scale, extra args
  OMP_NUM_THREADS=4 timeout "$(left)" "$bin/sgwam-policy" eval "$checkpoint" --device "$device" \
    --episodes-per-task "${EVAL_EPISODES:-2}" --max-steps "${EVAL_MAX_STEPS:-400}" --noise-scale "$2" \
    --out "$work/eval/$1" "${@:3}" >"$work/eval-$1.txt" 2>&1
}
for scale in ${EVAL_NOISES:-0}; do
  evaluate "trained-noise-$scale" "$scale" &
  evaluate "random-noise-$scale" "$scale" --random-weights &
done
wait
log "probed and evaluated"
if [ -n "${PACK_TO:-}" ]; then
  rm -f "$PACK_TO/trained.tar.gz"
  mkdir -p "$work/pack/eval"
  for dir in "$work"/eval/*/; do
    name=$(basename "$dir")
    mkdir -p "$work/pack/eval/$name"
    cp -r "$dir/eval.json" "$dir/strips" "$work/pack/eval/$name/" 2>/dev/null
  done
  "$bin/sgwam-trainer" export --checkpoint "$checkpoint" --out "$work/pack/policy" >/dev/null 2>&1
  pack long
fi
