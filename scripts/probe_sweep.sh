#!/usr/bin/env bash
# Below the knee, the probe: the denoiser-consistency probe alone at three (floor, tau) settings and
# inside fasa-plus's range, beside the static schedules around the knee and the K = 16 baseline, on the
# same paired seeds as scripts/knee_sweep.sh. The taus come from the probe's cosines on the calibration
# demonstrations (data/demos-calibrate, never evaluated), which put the probe's mean calls near the knee.
# Every run resumes from its episodes.jsonl.
#   bash scripts/probe_sweep.sh [TASK ...]     (default: the three tasks)
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
OUT=${OUT:-results/knee}
TASKS=("${@:-PickCube-v1 PushCube-v1 StackCube-v1}")
WORKERS=${WORKERS:-2}
MODES=(baseline static-5 static-6 static-8
       "probe[min=4,tau=0.005]" "probe[min=4,tau=0.003]" "probe[min=3,tau=0.004]" "fasa-plus-probe[min=4,tau=0.004]")
for task in ${TASKS[@]}; do
  episodes=${EPISODES:-300}
  if [ "$task" = StackCube-v1 ]; then episodes=${STACK_EPISODES:-100}; fi  # twice as long an episode
  $FASA eval --task "$task" --policy "checkpoints/$task" --sampler ddim --base-steps 16 --episodes "$episodes" \
    --workers "$WORKERS" --modes "${MODES[@]}" --out "$OUT/$task-ddim-16-probe"
done
$FASA report results/eval/*/ "$OUT"/*/ --out results/report --readme README.md --doc docs/reproduction.md
