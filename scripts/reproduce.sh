#!/usr/bin/env bash
# The ManiSkill3 reproduction: every run resumes from its episodes.jsonl, so this script
# can be killed and started again at any point. Episodes use rollout 2 (a rebuilt scene at
# every reset); a folder made with an older rollout is refused, not resumed.
#   bash scripts/reproduce.sh [TASK ...]     (default: the three tasks)
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=.venv/bin/fasa
TASKS=("${@:-PickCube-v1 PushCube-v1 StackCube-v1}")
EPISODES=${EPISODES:-100}
WORKERS=${WORKERS:-2}

for task in ${TASKS[@]}; do
  # 1. Paper-faithful: DDPM, K = 100, FASA, its ablations and the equal-budget statics.
  $FASA eval --task "$task" --policy "checkpoints/$task" --sampler ddpm --base-steps 100 --episodes "$EPISODES" --workers "$WORKERS" \
    --modes baseline fasa fasa-plus range-only step-only static-match static-match:fasa-plus \
    --out "results/eval/$task-ddpm-100"
  # 2. On a fast sampler: DDIM, K = 16.
  $FASA eval --task "$task" --policy "checkpoints/$task" --sampler ddim --base-steps 16 --episodes "$EPISODES" --workers "$WORKERS" \
    --modes baseline fasa fasa-plus static-match static-match:fasa-plus \
    --out "results/eval/$task-ddim-16"
done
# 3. The force-free variant (w_force = 0, the paper's LIBERO setting) on one task.
$FASA eval --task PickCube-v1 --policy checkpoints/PickCube-v1 --sampler ddpm --base-steps 100 --episodes "$EPISODES" --workers "$WORKERS" \
  --modes baseline fasa-force-free static-match:fasa-force-free --out results/eval/PickCube-v1-ddpm-100-force-free
# 4. The visuomotor policy (camera frames; its encoder is FASA's vision), once it is shipped:
#    DDIM-16 first (about 6 s per episode here), then the paper's DDPM-100 (about 15 s).
if [ -f checkpoints/PickCube-v1-rgb64/model.safetensors ]; then
  for sampler in "ddim 16" "ddpm 100"; do
    set -- $sampler
    $FASA eval --task PickCube-v1 --policy checkpoints/PickCube-v1-rgb64 --sampler "$1" --base-steps "$2" --episodes "$EPISODES" --workers "$WORKERS" \
      --modes baseline fasa fasa-force-free range-only step-only static-match --out "results/eval/PickCube-v1-rgb64-$1-$2"
  done
fi

# 5. The tables and plots: the README's headline block, the whole report in docs/reproduction.md.
# (with the below-the-knee runs of scripts/knee_sweep.sh where they exist)
$FASA report results/eval/*-dd[ip]m-*/ $(ls -d results/knee/*/ 2>/dev/null) --out results/report --readme README.md --doc docs/reproduction.md
