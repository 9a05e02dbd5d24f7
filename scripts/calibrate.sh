#!/usr/bin/env bash
# `fasa calibrate` on the three tasks at DDIM K=16, from 10 freshly planned demonstrations per
# task (data/demos-calibrate, git-ignored; seeds below 1000, so never the evaluation seeds).
#   bash scripts/calibrate.sh [TASK ...]
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
TASKS=("${@:-PickCube-v1 PushCube-v1 StackCube-v1}")
for task in ${TASKS[@]}; do
  $FASA data --tasks "$task" --num-demos 10 --root data/demos-calibrate
  $FASA calibrate --task "$task" --demos "data/demos-calibrate/$task" --sampler ddim --base-steps 16 \
    --out "results/calibrate/$task-ddim-16"
done
