#!/usr/bin/env bash
# Every GPU figure the open issues ask for, in one run on a GPU machine, stage by stage:
#
#   bench    the full-size training step: ours at BENCH_BATCHES (12,16) with activation
#            checkpointing BENCH_CHECKPOINTING (off,decoder), batch 32 with it on unless
#            BENCH_B32=0, then the PyTorch reference at 12 and 16
#            (bench/pytorch_reference/sgwam_step.py, BENCH_TORCH_BATCHES) unless BENCH_TORCH=0,
#            and with BENCH_TORCH_COMPILE=1 again with regional torch.compile,
#            same card; each configuration's phases carry their host syncs per step, and
#            its EMA pass is also timed replayed from a CUDA graph; BENCH_ARGS adds flags to
#            ours, and BASELINE_BIN (a folder of another build's binaries) runs ours again
#            from there, for an A/B of one change; BENCH_LARGEST=N searches the largest
#            batch that runs (up to N) with and without activation checkpointing
#   delta    the delta rule alone at that step's shape (sgwam-trainer delta-rule-bench): one
#            chunk and 64-token chunks, each UT transform, the fused chunk, and the transform
#            alone, then at the ladder's small model's shape; then one Gated DeltaNet layer
#            whole and stage by stage (sgwam-trainer gdn-bench)
#   graph    the training step captured as a CUDA graph (train.step_execution: cuda_graph) against the eager
#            step, batch GRAPH_BATCH (16), bf16: eager twice and captured once over the same
#            GRAPH_STEPS (50) steps after the same seed, then the step times and the largest
#            loss differences (bench/compare_losses.py): the graph's against the eager
#            step's own run-to-run noise
#   data     the host's side of the ladder's small SG-WAM (its config at batch 64) on a
#            100-episode store: the loader, and 1 and 6 batch builders at once with one
#            libtorch thread each (the pipeline's) and with one a core (libtorch's default);
#            BIN_DIR must hold the data_bench example (target/release/examples/data_bench)
#   small    the ladder's small SG-WAM step (bench/ladder-small-gpu.sh), and from
#            BASELINE_BIN too
#   ladder   a rung of the replication ladder (scripts/gpu-ladder.sh, configured by its own
#            variables: RUNGS, SYNTH_ARGS, ...), within LADDER_LIMIT_S (470) or what is left,
#            with the binaries of LADDER_BIN (default BIN_DIR); it packs into PACK_TO itself
#   teacher  our VGGT-1B teacher against the official implementation (#5), batches 8 and 32
#            (scripts/teacher-gpu-bench.sh)
#   rep      the ablation replication's training (#11): scripts/replicate-ablations.sh with
#            DEVICE=cuda, 8 trials at once, its STEPS calibrated by a short run of the same
#            sweeps to fill the time left; every trial's policy exported for evaluation
#            elsewhere (WORK_DIR/policies, index.txt names them), or with REP_EVAL=1 evaluated
#            here too (WORK_DIR/eval: replication.md and each trial's eval.json and strips)
#
#   scripts/gpu-measurements.sh BIN_DIR OFFICIAL_VGGT_DIR WORK_DIR [STAGES]
#
# BIN_DIR holds release binaries built on the dev machine (they find the GPU machine's
# libtorch through LD_LIBRARY_PATH, set here from its torch package). STAGES: comma-separated,
# default delta,bench,teacher,rep (ladder runs only when named). LIMIT_S (default 560): the whole run's time; each stage's
# timeout is cut from it, so a stage that runs long costs only itself. PACK_TO: when set,
# every finished stage is packed there as <stage>.tar.gz at once (what a time-limited remote
# call gets back even when a later stage is killed); files over 15 MB are split.
# The rep stage's scale: REP_DEVICE (cuda), REP_WORKERS (8), REP_EPISODES (800),
# REP_CALIBRATION_STEPS (100), REP_MIN_STEPS (200: fewer and it trains nothing), REP_RESERVE_S
# (100: the time kept after training for the probe, the export and packing). SWEEPS, OVERRIDES, NOISE_SCALE,
# PROBE_BATCHES and PROBE_JOBS reach scripts/replicate-ablations.sh as they are.
set -uo pipefail
cd "$(dirname "$0")/.."
bin=$(cd "${1:?usage: BIN_DIR OFFICIAL_VGGT_DIR WORK_DIR [STAGES]}" && pwd)
official=${2:?official vggt checkout}
work=${3:?work dir}
stages=,${4:-delta,bench,teacher,rep},
limit=${LIMIT_S:-560}
t0=$(date +%s)
elapsed() { echo $(($(date +%s) - t0)); }
left() { echo $((limit - $(elapsed))); }
# A stage's timeout: the seconds it asks for, or what is left of the run, less 10 s to pack.
within() { local rest=$(($(left) - 10)); echo $(($1 < rest ? $1 : rest)); }
log() { echo "[$(elapsed)s] $*"; }
mkdir -p "$work"
work=$(cd "$work" && pwd)
pack() {
  [ -n "${PACK_TO:-}" ] || return 0
  tar -czf "$work/$1.tar.gz" -C "$work" "$1"
  if [ "$(stat -c %s "$work/$1.tar.gz")" -gt 15000000 ]; then
    split -b 15M "$work/$1.tar.gz" "$PACK_TO/$1.tar.gz.part-"
  else
    cp "$work/$1.tar.gz" "$PACK_TO/"
  fi
  log "packed $1"
}

torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# cudarc opens libnccl.so; the nvidia-nccl wheel ships only libnccl.so.2.
nccl=$(python3 -c 'import os, nvidia.nccl as n; print(os.path.join(list(n.__path__)[0], "lib"))' 2>/dev/null || true)
if [ -n "$nccl" ]; then
  mkdir -p "$work/nccl" && ln -sf "$nccl/libnccl.so.2" "$work/nccl/libnccl.so"
  export LD_LIBRARY_PATH="$work/nccl:$nccl:$LD_LIBRARY_PATH"
fi
export PYTHONUNBUFFERED=1
env_info() {
  python3 -c 'import torch, transformers; print("torch", torch.__version__, "transformers", transformers.__version__, torch.cuda.get_device_name())'
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader
  echo "cores $(nproc)"
}

if [[ $stages == *,delta,* ]]; then
  # The delta rule alone at the full-size step's shape (batch 16, 188 tokens, 16 heads of
  # 128): one chunk and 64-token chunks, each with both forms of the UT transform, and the
  # transform timed on its own.
  out=$work/delta
  mkdir -p "$out"
  env_info >"$out/env.txt" 2>&1
  log "delta rule"
  timeout "$(within 90)" "$bin/sgwam-trainer" delta-rule-bench --device cuda --dtype bf16 \
    --batch 16 --seq 188 --heads 16 --key-dim 128 --value-dim 128 >"$out/delta_rule.txt" 2>&1
  echo "rc=$?" >>"$out/delta_rule.txt"
  cat "$out/delta_rule.txt"
  # The same at the ladder's small SG-WAM shape (batch 64, 4 heads of 32; its step runs fp32).
  timeout "$(within 60)" "$bin/sgwam-trainer" delta-rule-bench --device cuda --dtype f32 \
    --batch 64 --seq 188 --heads 4 --key-dim 32 --value-dim 32 >"$out/delta_rule_small.txt" 2>&1
  echo "rc=$?" >>"$out/delta_rule_small.txt"
  cat "$out/delta_rule_small.txt"
  # One full-size Gated DeltaNet layer, whole and stage by stage, at the same batch.
  timeout "$(within 90)" "$bin/sgwam-trainer" gdn-bench --device cuda --dtype bf16 \
    --preset qwen3.5-0.8b --batch 16 --seq 188 >"$out/gdn_layer.txt" 2>&1
  echo "rc=$?" >>"$out/gdn_layer.txt"
  cat "$out/gdn_layer.txt"
  pack delta
fi

if [[ $stages == *,data,* ]]; then
  out=$work/data
  mkdir -p "$out"
  env_info >"$out/env.txt" 2>&1
  log "data: the small SG-WAM's batches on the host"
  store=$work/data-store
  [ -f "$store/manifest.json" ] || timeout "$(within 120)" "$bin/sgwam-dataset" synth --out "$store" \
    --episodes 100 --seed 0 --image-size 128 --threads "$(nproc)" --perturbation 0.05 \
    --geometry-teacher 64 >"$out/synth.txt" 2>&1
  cache=$(ls -d "$store"/teacher-cache/*/ | head -1)
  for builders in 1 6; do
    for threads in 1 "$(nproc)"; do
      BUILDER_THREADS=$threads timeout "$(within 60)" "$bin/data_bench" examples/ladder/sgwam_small.yaml \
        8 "$builders" "data.url=$store" "data.teacher_cache=${cache%/}" data.threads=12 \
        2>&1 | tail -1 | tee -a "$out/data_bench.txt"
    done
  done
  pack data
fi

if [[ $stages == *,small,* ]]; then
  # The ladder's small SG-WAM step (bench/ladder-small-gpu.sh, SMALL_ROWS: fp32_64), from
  # these binaries and, with BASELINE_BIN, from those too.
  out=$work/small
  mkdir -p "$out"
  log "small: the ladder's model"
  ROWS=${SMALL_ROWS:-fp32_64} BENCH_WARMUP=8 timeout "$(within 120)" bench/ladder-small-gpu.sh "$bin" "$out/ours"
  if [ -n "${BASELINE_BIN:-}" ]; then
    ROWS=${SMALL_ROWS:-fp32_64} BENCH_WARMUP=8 timeout "$(within 120)" bench/ladder-small-gpu.sh "$BASELINE_BIN" "$out/baseline"
  fi
  pack small
fi

if [[ $stages == *,bench,* ]]; then
  out=$work/bench
  mkdir -p "$out"
  env_info 2>&1 | tee "$out/env.txt"
  # Ours from the binaries in $1, into $2.{jsonl,txt}.
  bench_ours() {
    timeout "$(within $((limit * 37 / 100)))" "$1/sgwam-trainer" bench --device cuda --precision bf16 \
      --batch "${BENCH_BATCHES:-12,16}" --warmup 8 --steps 4 \
      --checkpointing "${BENCH_CHECKPOINTING:-off,decoder}" ${BENCH_ARGS:-} \
      --json-out "$out/$2.jsonl" >"$out/$2.txt" 2>&1
    echo "rc=$?" >>"$out/$2.txt"
    pack bench
  }
  log "bench: ours"
  # BENCH_ARGS: more `sgwam-trainer bench` flags (`--set train.pad_tokens_to_multiple=64`,
  # `--capture-model-step`).
  bench_ours "$bin" ours
  # BASELINE_BIN: the same bench from another build's binaries (an A/B of one change on
  # one card), into ours_baseline.*.
  if [ -n "${BASELINE_BIN:-}" ]; then
    log "bench: ours at the baseline build"
    bench_ours "$BASELINE_BIN" ours_baseline
  fi
  # BENCH_LARGEST: the largest batch that runs with and without activation checkpointing,
  # searched up to that bound, into largest_batch.*.
  if [ -n "${BENCH_LARGEST:-}" ]; then
    log "bench: the largest batch"
    timeout "$(within 150)" "$bin/sgwam-trainer" bench --device cuda --precision bf16 --batch 16 \
      --warmup 1 --steps 1 --checkpointing off,decoder --largest-batch-up-to "$BENCH_LARGEST" \
      --json-out "$out/largest_batch.jsonl" >"$out/largest_batch.txt" 2>&1
    echo "rc=$?" >>"$out/largest_batch.txt"
    pack bench
  fi
  if [ "${BENCH_B32:-1}" = 1 ] && [ "$(elapsed)" -lt $((limit / 3)) ]; then
    timeout 50 "$bin/sgwam-trainer" bench --device cuda --precision bf16 --batch 32 --warmup 1 --steps 3 \
      --checkpointing decoder --json-out "$out/ours_b32.jsonl" >"$out/ours_b32.txt" 2>&1
    echo "rc=$?" >>"$out/ours_b32.txt"
  fi
  if [ "${BENCH_TORCH:-1}" = 1 ]; then
    log "bench: PyTorch reference"
    timeout "$(within $((limit * 30 / 100)))" python3 bench/pytorch_reference/sgwam_step.py --device cuda --dtype bf16 \
      --batch ${BENCH_TORCH_BATCHES:-12 16} --warmup 8 --steps 4 --instruction-tokens 47 --json-out "$out/torch.json" >"$out/torch.txt" 2>&1
    echo "rc=$?" >>"$out/torch.txt"
    # BENCH_TORCH_COMPILE=1: the reference again with regional torch.compile.
    if [ "${BENCH_TORCH_COMPILE:-0}" = 1 ]; then
      timeout "$(within $((limit * 30 / 100)))" python3 bench/pytorch_reference/sgwam_step.py --device cuda --dtype bf16 \
        --batch ${BENCH_TORCH_BATCHES:-12 16} --warmup 8 --steps 4 --instruction-tokens 47 --compile regional \
        --json-out "$out/torch_compile.json" >"$out/torch_compile.txt" 2>&1
      echo "rc=$?" >>"$out/torch_compile.txt"
    fi
  fi
  tail -n 30 "$out"/*.txt
  pack bench
fi

if [[ $stages == *,graph,* ]]; then
  out=$work/graph
  mkdir -p "$out"
  env_info >"$out/env.txt" 2>&1
  # Sequences padded to 64 tokens, so a few shapes cover every batch (each its own graph).
  for run in eager eager_again graph; do
    execution=host
    [ "$run" = graph ] && execution=cuda_graph
    log "graph: $run"
    timeout "$(within 150)" "$bin/sgwam-trainer" bench --device cuda --precision bf16 \
      --batch "${GRAPH_BATCH:-16}" --warmup 8 --steps "${GRAPH_STEPS:-50}" --checkpointing off \
      --set train.pad_tokens_to_multiple=64 --set "train.step_execution=$execution" \
      --json-out "$out/$run.jsonl" >"$out/$run.txt" 2>&1
    echo "rc=$?" >>"$out/$run.txt"
    pack graph
  done
  python3 bench/compare_losses.py "$out/eager.jsonl" "$out/eager_again.jsonl" "$out/graph.jsonl" \
    | tee "$out/summary.txt"
  pack graph
fi

if [[ $stages == *,ladder,* ]]; then
  log "ladder: ${RUNGS:-pixel_resnet}"
  ladder_limit=$(within "${LADDER_LIMIT_S:-470}")
  mkdir -p "${PACK_TO:-$work}"
  PACK_TO=${PACK_TO:-$work} timeout "$ladder_limit" scripts/gpu-ladder.sh "${LADDER_BIN:-$bin}" \
    "$ladder_limit" >"$work/ladder.txt" 2>&1
  log "ladder: rc=$?"
  tail -12 "$work/ladder.txt"
fi

if [[ $stages == *,teacher,* ]]; then
  log "teacher"
  budget=$(($(left) - 15 < 110 ? $(left) - 15 : 110))
  TEACHER_BATCHES=8,32 timeout "$budget" scripts/teacher-gpu-bench.sh "$bin/sgwam-trainer" "$official" \
    "$work/teacher" 2>&1 | tail -30
  pack teacher
fi

if [[ $stages == *,rep,* ]]; then
  # Synth and start (~40 s a replicate run, twice), calibration, export and packing.
  if [ "$(left)" -lt 240 ]; then
    log "rep: $(left) s left, too little"
    exit 0
  fi
  rep=$work/rep
  settings=(BIN="$bin" DEVICE="${REP_DEVICE:-cuda}" WORKERS="${REP_WORKERS:-8}" THREADS=2 BATCH=32
    EPISODES="${REP_EPISODES:-800}" EVAL="${REP_EVAL:-0}")
  calibration_steps=${REP_CALIBRATION_STEPS:-100}
  log "rep: calibration, $calibration_steps steps"
  # The calibration writes the store that the real run then reuses; it skips the probe.
  env "${settings[@]}" STEPS=$calibration_steps PROBE=0 EVAL=0 scripts/replicate-ablations.sh "$rep/calibration" >"$work/calibration.log" 2>&1
  # How long the calibration's sweeps trained, from the run's summary (`sgwam replicate`).
  took=$(python3 -c 'import json, sys; print(round(json.load(open(sys.argv[1]))["training_seconds"]))' \
    "$rep/calibration/replicate.json" 2>/dev/null)
  train_s=$(($(left) - ${REP_RESERVE_S:-100}))
  steps=$((calibration_steps * train_s / (${took:-0} > 0 ? took : 1)))
  steps=$((steps >= 100 ? steps / 10 * 10 : steps))
  log "rep: $calibration_steps steps took ${took:-?} s; $steps steps for ${train_s} s" | tee "$work/calibration.txt"
  if [ "$steps" -lt "${REP_MIN_STEPS:-200}" ]; then
    log "rep: too few steps"
    exit 0
  fi
  env "${settings[@]}" STEPS=$steps TRAIN_DEADLINE_S=$((train_s + 30)) STORE="$rep/calibration/store" \
    timeout $((train_s + ${REP_RESERVE_S:-100} - 40)) scripts/replicate-ablations.sh "$rep/out" 2>&1 | tail -20
  policies=$work/policies
  mkdir -p "$policies"
  tail -n +2 "$rep/out/variants.tsv" | while IFS=$'\t' read -r name job checkpoint; do
    [ -n "$checkpoint" ] || continue
    slug=$(echo "$name" | tr -c 'A-Za-z0-9_\n-' '_')
    "$bin/sgwam-trainer" export --checkpoint "$checkpoint" --out "$policies/$slug" >/dev/null 2>&1 &&
      echo "$name -> $slug ($(basename "$checkpoint"))"
  done | tee "$policies/index.txt"
  cp -r "$rep/out/sweeps" "$rep/out/variants.tsv" "$rep/out/replicate.log" "$rep/out/replicate.json" \
    "$work/calibration.txt" "$policies/"
  [ -d "$rep/out/probe" ] && cp -r "$rep/out/probe" "$policies/"
  pack policies
  if [ -f "$rep/out/replication.md" ]; then
    mkdir -p "$work/eval"
    cp -r "$rep/out/eval/." "$rep/out/replication.md" "$work/eval/"
    pack eval
  fi
fi
log "done"
