#!/usr/bin/env bash
# The LeRobot-trained DiffusionPolicy (scripts/lerobot_train.sh) in ManiSkill3 PickCube-v1 under FASA, with the
# project's paired harness: 100 paired episodes from env seed 1000, DDIM at K = 16 (the K of the project's own
# PickCube-v1 results beside it, results/eval/PickCube-v1-ddim-16 and results/knee/PickCube-v1-ddim-16), one worker,
# one thread. Needs `make lerobot-sim`. Writes results/lerobot/eval/PickCube-v1-lerobot-dp-ddim-16 and its report.
#   bash scripts/lerobot_eval.sh
# Environment: POLICY (runs/lerobot/PickCube-v1-dp/checkpoints/008000/pretrained_model, the final one), DEMOS (data/demos, for the
# MotionIndex statistics fasa-plus centres on), OUT, K (16), FASA (.venv/bin/fasa, for the report).
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
POLICY=${POLICY:-runs/lerobot/PickCube-v1-dp/checkpoints/008000/pretrained_model}
DEMOS=${DEMOS:-data/demos}
K=${K:-16}
OUT=${OUT:-results/lerobot/eval/PickCube-v1-lerobot-dp-ddim-$K}

# fasa-plus's MotionIndex centre and scale: the demonstrations' requests through the policy's own preprocessor
[ -f "$POLICY/fasa_stats.json" ] || .venv-lerobot/bin/python -m fasa.adapters.lerobot_eval stats "$POLICY" "$DEMOS"
.venv-lerobot/bin/fasa eval --task PickCube-v1 --policy "$POLICY" --policy-format lerobot --sampler ddim \
  --base-steps "$K" --episodes 100 --seed 1000 --workers 1 --threads 1 --out "$OUT" \
  --modes baseline fasa fasa-plus static-match static-match:fasa-plus \
          static-1 static-2 static-3 static-4 static-5 static-6 static-8
"${FASA:-.venv/bin/fasa}" report "$OUT" --out "$OUT/report" || echo "fasa report failed (see above)"
