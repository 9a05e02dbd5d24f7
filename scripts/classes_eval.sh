#!/usr/bin/env bash
# The new policy classes under FASA (issue "Two more policy classes"): for each shipped TASK-CLASS
# checkpoint, paired evaluations at the class's own sampler, at its baseline K and at the second K,
# with FASA's modes, their equal-budget static schedules and the static curve. Resumable.
#   bash scripts/classes_eval.sh [CHECKPOINT ...]    (default: every checkpoints/*-dit and *-flow)
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
EPISODES=${EPISODES:-100}
WORKERS=${WORKERS:-2}
POLICIES=("${@:-$(ls -d checkpoints/*-dit checkpoints/*-flow 2>/dev/null)}")
ADAPTIVE=(fasa fasa-plus fasa-force-free range-only step-only)
MATCH=(static-match static-match:fasa-plus static-match:fasa-force-free static-match:range-only static-match:step-only)
for policy in ${POLICIES[@]}; do
  name=$(basename "$policy")
  task=${name%-dit}; task=${task%-flow}
  case "$name" in
    *-dit)  sampler=dpm;   runs=("5:static-1 static-2 static-3" "10:static-1 static-2 static-3 static-5") ;;
    *-flow) sampler=euler; runs=("10:static-1 static-2 static-3 static-4 static-6" "32:static-1 static-2 static-3 static-4 static-6 static-10") ;;
  esac
  for run in "${runs[@]}"; do
    k=${run%%:*}; statics=${run#*:}
    $FASA eval --task "$task" --policy "$policy" --sampler "$sampler" --base-steps "$k" --episodes "$EPISODES" \
      --workers "$WORKERS" --modes baseline "${ADAPTIVE[@]}" "${MATCH[@]}" $statics --out "results/eval/$name-$sampler-$k"
  done
done
