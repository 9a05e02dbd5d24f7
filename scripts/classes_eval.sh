#!/usr/bin/env bash
# The new policy classes under FASA (issue "Two more policy classes"): for each shipped TASK[-rgbSIZE]-CLASS
# checkpoint, paired evaluations at the class's own sampler, at its baseline K and at the second K, with
# FASA's modes, their equal-budget static schedules and the static curve; then, at the baseline K and in a
# folder of its own, the probe modes of "Below the knee" (their defaults: not tuned on these policies)
# beside the baseline. Resumable; the report fills the README's and docs/classes.md's classes block.
#   bash scripts/classes_eval.sh [CHECKPOINT ...]    (default: every checkpoints/*-dit and *-flow)
#   REPORT_ONLY=1 bash scripts/classes_eval.sh       (just the report, from what is finished)
#   NO_REPORT=1 ...                                   (evaluations only, e.g. several at once)
#   CAMERA_ALL=1 ...                                  (a camera policy: also the other modes, the static curve, the probe)
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
EPISODES=${EPISODES:-100}
WORKERS=${WORKERS:-2}
POLICIES=("${@:-$(ls -d checkpoints/*-dit checkpoints/*-flow 2>/dev/null)}")
ADAPTIVE=(fasa fasa-plus fasa-force-free range-only step-only)
MATCH=(static-match static-match:fasa-plus static-match:fasa-force-free static-match:range-only static-match:step-only)
PROBE_MODES=(baseline probe fasa-plus-probe static-match:probe static-match:fasa-plus-probe)
if [ -z "${REPORT_ONLY:-}" ]; then
  for policy in ${POLICIES[@]}; do
    name=$(basename "$policy")
    task=${name%-dit}; task=${task%-flow}; task=${task%-rgb*}
    case "$name" in
      *-dit)  sampler=dpm;   runs=("5:static-1 static-2 static-3" "10:static-1 static-2 static-3 static-5") ;;
      *-flow) sampler=euler; runs=("10:static-1 static-2 static-3 static-4 static-6" "32:static-1 static-2 static-3 static-4 static-6 static-10") ;;
      *) echo "classes_eval.sh: $policy is neither a -dit nor a -flow checkpoint" >&2; exit 2 ;;
    esac
    base_k=${runs[0]%%:*}
    if [[ "$name" == *-rgb* ]]; then
      # a camera policy renders every env step on the CPU: first, at both K, the force-free run the issue
      # names (the paper's Evo-1 row is vision-only) with fasa, each beside the static schedule of its mean
      # steps; CAMERA_ALL=1 then adds, in a folder of their own, the other modes and the static curve
      for run in "${runs[@]}"; do
        k=${run%%:*}
        $FASA eval --task "$task" --policy "$policy" --sampler "$sampler" --base-steps "$k" --episodes "$EPISODES" \
          --workers "$WORKERS" --modes baseline fasa-force-free fasa static-match:fasa-force-free static-match \
          --out "results/eval/$name-$sampler-$k-force-free"
      done
      [ -n "${CAMERA_ALL:-}" ] || continue
      adaptive=(fasa-plus range-only step-only); match=(static-match:fasa-plus static-match:range-only static-match:step-only)
      # Euler's N steps are the same call at any K (FlowMatchingSampler has no K; the state flow runs give
      # the same episodes for static-N at K = 10 and 32, and K = 10's baseline is K = 32's static-10), so
      # the base K folder's static curve serves both K and the second K runs no static-N of its own
      curve_at_second_k=no
    else
      adaptive=("${ADAPTIVE[@]}"); match=("${MATCH[@]}"); curve_at_second_k=yes
    fi
    for run in "${runs[@]}"; do
      k=${run%%:*}; statics=${run#*:}
      [ "$k" = "$base_k" ] || [ "$curve_at_second_k" = yes ] || statics=""
      $FASA eval --task "$task" --policy "$policy" --sampler "$sampler" --base-steps "$k" --episodes "$EPISODES" \
        --workers "$WORKERS" --modes baseline "${adaptive[@]}" "${match[@]}" $statics --out "results/eval/$name-$sampler-$k"
      if [ "$k" = "$base_k" ]; then
        $FASA eval --task "$task" --policy "$policy" --sampler "$sampler" --base-steps "$k" --episodes "$EPISODES" \
          --workers "$WORKERS" --modes "${PROBE_MODES[@]}" --out "results/eval/$name-$sampler-$k-probe"
      fi
    done
  done
  # the one adaptive mode that beat the static schedule of its mean steps (PushCube-v1-flow, fasa-force-free
  # vs static-4 at Euler K=10), run again on fresh seeds 1100-1199 before reading anything into it
  if [ -z "${*:-}" ] && [ -d checkpoints/PushCube-v1-flow ]; then
    $FASA eval --task PushCube-v1 --policy checkpoints/PushCube-v1-flow --sampler euler --base-steps 10 --episodes "$EPISODES" \
      --seed 1100 --workers "$WORKERS" --modes baseline fasa-force-free static-match:fasa-force-free static-4 \
      --out results/eval/PushCube-v1-flow-euler-10-seeds1100
  fi
fi
[ -z "${NO_REPORT:-}" ] || exit 0   # NO_REPORT=1: leave the report to a later call
$FASA report $(ls -d results/eval/*-dit-dpm-*/ results/eval/*-flow-euler-*/ 2>/dev/null) --out results/classes/report \
  --readme README.md --doc docs/classes.md --block classes
