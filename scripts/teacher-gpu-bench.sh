#!/usr/bin/env bash
# On a GPU machine: frames/s of our VGGT teacher (tch, bf16, random 1B weights) and of the
# official PyTorch implementation on the same GPU in the same run, plus an end-to-end
# teacher-cache build of a synthetic store. Writes gpu.txt, ours.txt, official.txt to OUT_DIR.
#
#   scripts/teacher-gpu-bench.sh SGWAM_TRAINER OFFICIAL_VGGT_DIR [OUT_DIR]
#
# SGWAM_TRAINER: a sgwam-trainer binary built on the dev machine (it finds the GPU machine's
# libtorch through LD_LIBRARY_PATH, set here from that machine's torch package).
# OFFICIAL_VGGT_DIR: the folder holding the official `vggt` package (released code, commit
# 44b3afbd1869d8bde4894dd8ea1e293112dd5eba).
set -euo pipefail
cd "$(dirname "$0")/.."
trainer=$1
official=$2
out=${3:-.}
mkdir -p "$out"
torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
"$trainer" teacher-bench --device cuda --dtype bf16 --batch-sizes ${TEACHER_BATCHES:-1,8,32,64} \
  --cache-episodes 16 --cache-batch-size 32 2>&1 | tee "$out/ours.txt"
python3 tests/python/vggt_bench.py --official "$official" --batch-sizes ${TEACHER_BATCHES:-1,8,32,64} 2>&1 \
  | tee "$out/official.txt"
