#!/usr/bin/env bash
# Where the ladder's small SG-WAM spends a training step on a GPU: `sgwam-trainer bench` of
# bench/ladder_sgwam_small.yaml in fp32 (the ladder's precision) at batch 16 and 64, in bf16
# at 64, with the views patchified on the host instead of the GPU at 64, and with the batches
# built on the training thread (no prefetch) at 64. ROWS picks some of them (default: all);
# DEVICE (cuda), BENCH_WARMUP (3) and BENCH_STEPS (10) are passed to the bench.
#
#   bench/ladder-small-gpu.sh BIN_DIR OUT_DIR
set -uo pipefail
bin=${1:?usage: BIN_DIR OUT_DIR}
out=${2:?usage: BIN_DIR OUT_DIR}
mkdir -p "$out"
torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null)
[ -n "$torch_lib" ] && export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
config=bench/ladder_sgwam_small.yaml
declare -A args=(
  [fp32_16]="--config $config --precision fp32 --batch 16"
  [fp32_64]="--config $config --precision fp32 --batch 64"
  [bf16_64]="--config $config --precision bf16 --batch 64"
  [fp32_host_pixels_64]="--config $config --precision fp32 --batch 64 --set train.preprocess_on_device=false"
  [fp32_no_prefetch_64]="--config bench/ladder_sgwam_small_no_prefetch.yaml --precision fp32 --batch 64"
)
rows=${ROWS:-fp32_16 fp32_64 bf16_64 fp32_host_pixels_64 fp32_no_prefetch_64}
for name in $rows; do
  [ -n "${args[$name]:-}" ] || { echo "no bench row $name" >&2; exit 2; }
  # shellcheck disable=SC2086 # the row's arguments split into words
  "$bin/sgwam-trainer" bench --device "${DEVICE:-cuda}" --warmup "${BENCH_WARMUP:-3}" --steps "${BENCH_STEPS:-10}" \
    --json-out "$out/$name.jsonl" \
    ${args[$name]} >"$out/$name.txt" 2>&1 || echo "$name failed (exit $?)" >>"$out/$name.txt"
done
for name in $rows; do
  echo "== $name"
  grep -v '^{' "$out/$name.txt" | grep -v 'Memory.cpp' | tail -20
done
