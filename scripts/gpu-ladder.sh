#!/usr/bin/env bash
# The ladder's rungs at scale within a time budget on a GPU machine (docs/replication.md): a
# store of EPISODES demonstrations, then each rung of RUNGS trained for as many steps as its
# share of the budget allows and evaluated closed loop on the same machine.
#
#   scripts/gpu-ladder.sh BIN_DIR LIMIT_S
#
# Run from the repository root: the rungs' configs are examples/ladder/<rung>.yaml, whose
# store is runs/ladder/store. RUNGS (default pixel_resnet) lists the configs; DATA_THREADS
# (12) sets their decoding threads and SETS adds `PATH=VALUE` overrides; MIN_STEPS (1000)
# bounds a rung's steps from below, STEPS (unset: calibrated to the time) sets them; EPISODES
# (2000: 50 per task), EVAL_EPISODES (10 per task: 100 a suite), EVAL_TASKS (10 a suite),
# EVAL_MAX_STEPS (400), CAL_STEPS (40), RESERVE_S
# (time kept for evaluation, 150) and DEVICE (cuda) tune it. Results are packed into
# PACK_TO/PACK_NAME.tar.gz (ladder) after every stage, so a run cut short keeps what it
# finished. SYNTH_THREADS (16) writes the store; an existing store is reused whatever
# EPISODES says; RUNGS="" only writes it, so that several rungs can then train side by
# side. Rungs that need a teacher cache (sgwam_small) are not run by this script.
set -uo pipefail
bin=$(cd "${1:?usage: BIN_DIR LIMIT_S}" && pwd)
limit=${2:?time limit in seconds}
device=${DEVICE:-cuda}
work=runs/ladder
mkdir -p "$work"
t0=$(date +%s)
elapsed() { echo $(($(date +%s) - t0)); }
log() { echo "[$(elapsed)s] $*" | tee -a "$work/log.txt"; }
torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null)
[ -n "$torch_lib" ] && export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
pack() {
  [ -n "${PACK_TO:-}" ] || return 0
  tar -czf "$PACK_TO/${PACK_NAME:-ladder}.tar.gz" --exclude='*.safetensors' --exclude=store "$work"
}
last_checkpoint() { ls -d "$1"/checkpoints/step-* 2>/dev/null | sort | tail -1; }

if [ -f "$work/store/manifest.json" ]; then
  log "reusing the store of an earlier call"
else
log "synth: ${EPISODES:-2000} episodes"
"$bin/sgwam-dataset" synth --out "$work/store" --episodes "${EPISODES:-2000}" --seed 0 \
  --image-size 128 --threads "${SYNTH_THREADS:-16}" >"$work/synth.txt" 2>&1 \
  || { log "synth failed"; pack; exit 1; }
log "store written: $(du -sh "$work/store" | cut -f1)"
fi
pack

rungs=(${RUNGS-pixel_resnet})
# Decoding threads for the machine's cores (the committed configs use 2).
sets=(--set "data.threads=${DATA_THREADS:-12}")
for extra in ${SETS:-}; do sets+=(--set "$extra"); done
for i in "${!rungs[@]}"; do
  rung=${rungs[$i]}
  run="$work/$rung-$(date +%s)"
  cal="$run-calibration"
  start=$(date +%s)
  if [ -n "${STEPS:-}" ]; then
    steps=$STEPS
    log "$rung: $steps steps"
  else
  "$bin/sgwam-trainer" train --config "examples/ladder/$rung.yaml" --out "$cal" \
    --steps "${CAL_STEPS:-40}" --set optim.warmup_steps=1 --set train.checkpoint_every=0 \
    "${sets[@]}" --device "$device" >"$cal.txt" 2>&1 || { log "$rung calibration failed"; pack; continue; }
  # Start-up is counted in: an overestimate, so the budget holds.
  per_step=$(python3 -c "print(max(0.01, ($(date +%s) - $start) / ${CAL_STEPS:-40}))")
  left=$((limit - $(elapsed) - ${RESERVE_S:-150} * (${#rungs[@]} - i)))
  share=$((left / (${#rungs[@]} - i)))
  steps=$(python3 -c "print(max(${MIN_STEPS:-1000}, int($share / $per_step) // 500 * 500))")
  log "$rung: $per_step s a step with start-up, $steps steps in ${share}s"
  fi
  "$bin/sgwam-trainer" train --config "examples/ladder/$rung.yaml" --out "$run" \
    --steps "$steps" "${sets[@]}" --device "$device" >"$run.txt" 2>&1 || log "$rung training failed"
  checkpoint=$(last_checkpoint "$run")
  log "$rung trained: $checkpoint"
  pack
  [ -n "$checkpoint" ] || continue
  # One evaluator a suite, side by side: the simulator runs on the CPU.
  for suite in spatial object goal long; do
    "$bin/sgwam-policy" eval "$checkpoint" --device "$device" --suite "$suite" \
      --episodes-per-task "${EVAL_EPISODES:-10}" --tasks-per-suite "${EVAL_TASKS:-10}" \
      --max-steps "${EVAL_MAX_STEPS:-400}" --out "$run-eval-$suite" \
      >"$run-eval-$suite.txt" 2>&1 || log "$rung $suite evaluation failed" &
  done
  wait
  log "$rung evaluated"
  pack
done
log "done"
cat "$work"/*-eval-*.txt 2>/dev/null
