#!/usr/bin/env bash
# Below the knee: the static DDIM curve (N = 1..8 and K = 16) and adaptive configurations whose
# mean steps fall near the knee, on the same paired seeds. Every run resumes from its
# episodes.jsonl, so this script can be killed and started again at any point.
#   bash scripts/knee_sweep.sh [TASK ...]     (default: the three tasks)
# EPISODES (default 300: near the knee a paired difference of about 5 points is resolvable)
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
OUT=${OUT:-results/knee}
TASKS=("${@:-PickCube-v1 PushCube-v1 StackCube-v1}")
WORKERS=${WORKERS:-2}
MODES=(baseline static-1 static-2 static-3 static-4 static-5 static-6 static-8
       fasa-plus "fasa-plus[min=3]" "fasa-plus[min=4]" "fasa-plus[min=3,s0=3]")
for task in ${TASKS[@]}; do
  episodes=${EPISODES:-300}
  if [ "$task" = StackCube-v1 ]; then episodes=${STACK_EPISODES:-100}; fi  # twice as long an episode
  $FASA eval --task "$task" --policy "checkpoints/$task" --sampler ddim --base-steps 16 --episodes "$episodes" \
    --workers "$WORKERS" --modes "${MODES[@]}" --out "$OUT/$task-ddim-16"
done
# The static curve of DPM-Solver++ (the sampler RDT uses), 100 paired episodes.
for task in ${TASKS[@]}; do
  $FASA eval --task "$task" --policy "checkpoints/$task" --sampler dpm --base-steps 16 --episodes "${DPM_EPISODES:-100}" \
    --workers "$WORKERS" --modes baseline static-1 static-2 static-3 static-5 static-8 --out "$OUT/$task-dpm-16"
done
$FASA report results/eval/*-dd[ip]m-*/ "$OUT"/*/ --out results/report --readme README.md --doc docs/reproduction.md
