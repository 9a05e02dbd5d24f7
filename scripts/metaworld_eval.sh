#!/usr/bin/env bash
# Meta-World MT10 under FASA (issue "A second benchmark family"): the shipped multi-task policy
# (checkpoints/MT10) on each of the ten tasks, paired episodes from seed 1000, DDIM at K = 16
# (as the ManiSkill3 knee sweeps), with FASA's modes, their equal-budget static schedules and the
# static curve; then the report into the README's metaworld block. Resumable: run it again after a kill.
#   bash scripts/metaworld_eval.sh [TASK ...]       (default: the ten MT10 tasks)
#   EPISODES=50 WORKERS=2 K=16 bash scripts/metaworld_eval.sh
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
EPISODES=${EPISODES:-50}
WORKERS=${WORKERS:-2}
K=${K:-16}
MAX_STEPS=${MAX_STEPS:-200}   # the cap `fasa ship` measured the baseline with (see the README)
MT10=(reach-v3 push-v3 pick-place-v3 door-open-v3 drawer-open-v3 drawer-close-v3 button-press-topdown-v3
      peg-insert-side-v3 window-open-v3 window-close-v3)
TASKS=("${@:-${MT10[@]}}")
MODES=(baseline fasa fasa-plus fasa-force-free static-2 static-4 static-8
       static-match static-match:fasa-plus static-match:fasa-force-free)
# the probe of "Below the knee" (its ManiSkill3 settings, not tuned here) beside the baseline and static-4,
# in a folder of its own: the baseline and static-4 episodes must equal the first folder's, episode for episode
PROBE_MODES=(baseline static-4 "probe[min=4,tau=0.003]" "fasa-plus-probe[min=4,tau=0.004]")
for task in ${TASKS[@]}; do
  $FASA eval --task "$task" --policy checkpoints/MT10 --sampler ddim --base-steps "$K" --episodes "$EPISODES" \
    --max-episode-steps "$MAX_STEPS" --workers "$WORKERS" --modes "${MODES[@]}" --out "results/metaworld/eval/$task-ddim-$K"
  $FASA eval --task "$task" --policy checkpoints/MT10 --sampler ddim --base-steps "$K" --episodes "$EPISODES" \
    --max-episode-steps "$MAX_STEPS" --workers "$WORKERS" --modes "${PROBE_MODES[@]}" \
    --out "results/metaworld/eval/$task-ddim-$K-probe"
done
$FASA report results/metaworld/eval/*-ddim-"$K"/ results/metaworld/eval/*-ddim-"$K"-probe/ --out results/metaworld/report --readme README.md \
  --doc docs/metaworld.md --block metaworld
