#!/usr/bin/env bash
# Where the ladder's small SG-WAM spends a training step on a GPU: `sgwam-trainer bench` of
# bench/ladder_sgwam_small.yaml in fp32 (the ladder's precision) at batch 16 and 64, in bf16
# at 64, and with the batches built on the training thread (no prefetch) at 64.
#
#   bench/ladder-small-gpu.sh BIN_DIR OUT_DIR
set -uo pipefail
bin=${1:?usage: BIN_DIR OUT_DIR}
out=${2:?usage: BIN_DIR OUT_DIR}
mkdir -p "$out"
torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null)
[ -n "$torch_lib" ] && export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
run() {
  local name=$1; shift
  "$bin/sgwam-trainer" bench --device cuda --warmup 3 --steps 10 --json-out "$out/$name.jsonl" "$@" \
    >"$out/$name.txt" 2>&1 || echo "$name failed (exit $?)" >>"$out/$name.txt"
}
run fp32 --config bench/ladder_sgwam_small.yaml --precision fp32 --batch 16,64
run bf16 --config bench/ladder_sgwam_small.yaml --precision bf16 --batch 64
run fp32_no_prefetch --config bench/ladder_sgwam_small_no_prefetch.yaml --precision fp32 --batch 64
for name in fp32 bf16 fp32_no_prefetch; do
  echo "== $name"
  grep -v '^{' "$out/$name.txt" | grep -v 'Memory.cpp' | tail -20
done
