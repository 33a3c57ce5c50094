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
# (2000: 50 per task), EVAL_SUITES (spatial object goal long), EVAL_EPISODES (10 per task:
# 100 a suite), EVAL_TASKS (10 a suite, the first of each),
# EVAL_MAX_STEPS (400), EVAL_ARGS (more `sgwam-policy eval` flags, e.g. `--shared-layout 3`), PACK_WEIGHTS (1: also pack each rung's last checkpoint), TRAIN_LIMIT_S (a rung's training time, unset: what LIMIT_S leaves), CAL_STEPS (40), RESERVE_S
# (time kept for evaluation, 150), PACK_RESERVE_S (time kept to pack, 30) and DEVICE (cuda) tune it. Results are packed into
# PACK_TO/PACK_NAME.tar.gz (ladder) after every stage, so a run cut short keeps what it
# finished. SYNTH_THREADS (16) writes the store and SYNTH_ARGS adds `sgwam-dataset synth`
# flags (`--perturbation 0.05`, `--geometry-teacher 64`); an existing store is reused whatever
# EPISODES says. A store with a geometry-teacher cache hands it to every rung as
# `data.teacher_cache` (sgwam_small needs one). SIDE_BY_SIDE=1 trains and evaluates the
# rungs concurrently on the one card; a RUNGS entry RUNG:STEPS fixes that rung's steps
# (with SIDE_BY_SIDE every rung needs them, from its entry or STEPS: no calibration), and
# RUNG:STEPS:PATH=VALUE,... gives that entry overrides of its own (its run is RUNG-vI, I its
# place in RUNGS), so one config compares variants side by side.
# RESUME=1 trains each rung in runs/ladder/RUNG and continues from its latest checkpoint
# there, so a later call on the same machine goes on from where TRAIN_LIMIT_S stopped an
# earlier one; on a fresh machine, from the weights-RUNG.tar.gz.part-* an earlier call packed,
# placed in CARRIED (runs/carried). NO_EVAL=1 stops after training.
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
  # Rungs side by side pack concurrently: each writes its own file, then renames it.
  local tarball="$PACK_TO/${PACK_NAME:-ladder}.tar.gz"
  tar -czf "$tarball.$BASHPID" --exclude='*.safetensors' --exclude=store "$work" 2>/dev/null
  mv -f "$tarball.$BASHPID" "$tarball"
}
last_checkpoint() { ls -d "$1"/checkpoints/step-* 2>/dev/null | sort | tail -1; }

if [ -f "$work/store/manifest.json" ]; then
  log "reusing the store of an earlier call"
else
log "synth: ${EPISODES:-2000} episodes"
"$bin/sgwam-dataset" synth --out "$work/store" --episodes "${EPISODES:-2000}" --seed 0 \
  --image-size 128 --threads "${SYNTH_THREADS:-16}" ${SYNTH_ARGS:-} >"$work/synth.txt" 2>&1 \
  || { log "synth failed"; pack; exit 1; }
log "store written: $(du -sh "$work/store" | cut -f1)"
fi
pack

rungs=(${RUNGS-pixel_resnet})
# Decoding threads for the machine's cores (the committed configs use 2).
sets=(--set "data.threads=${DATA_THREADS:-12}")
for extra in ${SETS:-}; do sets+=(--set "$extra"); done
cache=$(ls -d "$work"/store/teacher-cache/* 2>/dev/null | head -1)

run_rung() {
  # An entry is RUNG, RUNG:STEPS or RUNG:STEPS:PATH=VALUE,PATH=VALUE (that rung's own
  # overrides; its runs are named RUNG-vI, I its place in RUNGS).
  local i=$1 rung entry_steps entry_sets
  IFS=: read -r rung entry_steps entry_sets <<<"${rungs[$1]}"
  local steps=${entry_steps:-${STEPS:-}} name=$rung
  [ -n "$entry_sets" ] && name="$rung-v$i"
  local run="$work/$name-$(date +%s)" checkpoint
  local -a resume=()
  if [ "${RESUME:-0}" = 1 ]; then
    run="$work/$name"
    resume=(--resume)
    # On a fresh machine, the checkpoint an earlier call packed (CARRIED holds its parts).
    local carried=${CARRIED:-runs/carried}
    if [ ! -d "$run/checkpoints" ] && ls "$carried/weights-$name.tar.gz.part-"* >/dev/null 2>&1; then
      cat "$carried/weights-$name.tar.gz.part-"* | tar -xz --exclude='*/store/manifest.json'
      log "$name: unpacked the carried checkpoint $(ls "$run/checkpoints" | tail -1)"
    fi
  fi
  local cal="$run-calibration" start per_step left share
  start=$(date +%s)
  local -a sets=("${sets[@]}")
  local extra
  for extra in ${entry_sets//,/ }; do sets+=(--set "$extra"); done
  case "$rung" in sgwam*) [ -n "$cache" ] && sets+=(--set "data.teacher_cache=$cache") ;; esac
  if [ -n "$steps" ]; then
    log "$name: $steps steps"
  else
  "$bin/sgwam-trainer" train --config "examples/ladder/$rung.yaml" --out "$cal" \
    --steps "${CAL_STEPS:-40}" --set optim.warmup_steps=1 --set train.checkpoint_every=0 \
    "${sets[@]}" --device "$device" >"$cal.txt" 2>&1 || { log "$name calibration failed"; pack; return 0; }
  # Start-up is counted in: an overestimate, so the budget holds.
  per_step=$(python3 -c "print(max(0.01, ($(date +%s) - $start) / ${CAL_STEPS:-40}))")
  left=$((limit - $(elapsed) - ${RESERVE_S:-150} * (${#rungs[@]} - i)))
  share=$((left / (${#rungs[@]} - i)))
  steps=$(python3 -c "print(max(${MIN_STEPS:-1000}, int($share / $per_step) // 500 * 500))")
  log "$name: $per_step s a step with start-up, $steps steps in ${share}s"
  fi
  # TRAIN_LIMIT_S stops a rung's training after that long; its last checkpoint is evaluated.
  # Training also stops in time to pack: what LIMIT_S leaves after PACK_RESERVE_S (30), and
  # after RESERVE_S too where the rung is evaluated here.
  local keep=${PACK_RESERVE_S:-30}
  [ "${NO_EVAL:-0}" = 1 ] || keep=$((keep + ${RESERVE_S:-150}))
  local train_limit=$((limit - $(elapsed) - keep))
  [ "$train_limit" -gt 0 ] || { log "$name: no time left to train"; pack; return 0; }
  if [ -n "${TRAIN_LIMIT_S:-}" ] && [ "$TRAIN_LIMIT_S" -lt "$train_limit" ]; then
    train_limit=$TRAIN_LIMIT_S
  fi
  timeout "$train_limit" "$bin/sgwam-trainer" train --config "examples/ladder/$rung.yaml" \
    --out "$run" --steps "$steps" "${resume[@]}" "${sets[@]}" --device "$device" >>"$run.txt" 2>&1 \
    || log "$name training stopped (exit $?)"
  checkpoint=$(last_checkpoint "$run")
  log "$name trained: $checkpoint"
  pack
  # PACK_WEIGHTS=1 also packs the last checkpoint with its weights and the store's manifest
  # (its action statistics), enough to evaluate it or resume from it elsewhere, in parts of
  # 15 MiB (cat weights-RUNG.tar.gz.part-* | tar -xz).
  if [ "${PACK_WEIGHTS:-0}" = 1 ] && [ -n "$checkpoint" ] && [ -n "${PACK_TO:-}" ]; then
    rm -f "$PACK_TO/weights-$name.tar.gz.part-"*
    tar -cz "$checkpoint" "$run/config.yaml" "$work/store/manifest.json" \
      | split -b 15M - "$PACK_TO/weights-$name.tar.gz.part-"
  fi
  [ -n "$checkpoint" ] && [ "${NO_EVAL:-0}" != 1 ] || return 0
  # One evaluator a suite, side by side (the simulator runs on the CPU), each packed as it
  # ends, so a call cut short keeps the suites that finished.
  for suite in ${EVAL_SUITES:-spatial object goal long}; do
    if "$bin/sgwam-policy" eval "$checkpoint" --device "$device" --suite "$suite" \
      --episodes-per-task "${EVAL_EPISODES:-10}" --tasks-per-suite "${EVAL_TASKS:-10}" \
      --max-steps "${EVAL_MAX_STEPS:-400}" ${EVAL_ARGS:-} --out "$run-eval-$suite" \
      >"$run-eval-$suite.txt" 2>&1; then pack; else log "$name $suite evaluation failed"; fi &
  done
  wait
  log "$name evaluated"
  pack
}

if [ "${SIDE_BY_SIDE:-0}" = 1 ]; then
  for entry in "${rungs[@]}"; do
    IFS=: read -r _ entry_steps _ <<<"$entry"
    [ -n "${STEPS:-}" ] || [ -n "$entry_steps" ] \
      || { log "SIDE_BY_SIDE needs STEPS or RUNG:STEPS ($entry)"; exit 1; }
  done
  for i in "${!rungs[@]}"; do run_rung "$i" & done
  wait
else
  for i in "${!rungs[@]}"; do run_rung "$i"; done
fi
pack
log "done"
cat "$work"/*-eval-*.txt 2>/dev/null || true
