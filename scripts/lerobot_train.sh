#!/usr/bin/env bash
# LeRobot's DiffusionPolicy on the project's ManiSkill3 PickCube-v1 demonstrations, trained by LeRobot's own
# entry point (lerobot-train) on one CPU core; the exact commands behind checkpoints/PickCube-v1-lerobot-dp and
# results/lerobot/train/. Needs `make lerobot-sim` (.venv-lerobot with ManiSkill3 and h5py) and `make setup`.
#   bash scripts/lerobot_train.sh            # demos -> LeRobot dataset -> training (resumes a killed run)
# Environment: DEMOS (data/demos), DATASET (data/lerobot/PickCube-v1), RUN (runs/lerobot/PickCube-v1-dp),
# STEPS (8000), BATCH (64), FASA (.venv/bin/fasa: the main venv's, for the demonstrations).
# What ran for the committed run (results/lerobot/train/), from the repository root:
#   STEPS=10000 nohup bash scripts/lerobot_train.sh > runs/lerobot/train-part1.log 2>&1 &   # killed after step 1000's
#   STEPS=8000  nohup bash scripts/lerobot_train.sh > runs/lerobot/train-part2.log 2>&1 &   # checkpoint; resumed to 8000
#   .venv/bin/python scripts/lerobot_train_log.py runs/lerobot/PickCube-v1-dp runs/lerobot/train-part1.log \
#       runs/lerobot/train-part2.log --resumed-at 1000 --out results/lerobot/train
# (10000 steps were planned; once the shared machine's speed was known, 8000 fitted the time box.)
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 WANDB_MODE=disabled
DEMOS=${DEMOS:-data/demos}
DATASET=${DATASET:-data/lerobot/PickCube-v1}
RUN=${RUN:-runs/lerobot/PickCube-v1-dp}
STEPS=${STEPS:-8000}
BATCH=${BATCH:-64}

# 1. the demonstrations (motion-planned, 100 successes from seed 0; the project's own policy was trained on these)
"${FASA:-.venv/bin/fasa}" data --tasks PickCube-v1 --num-demos 100 --root "$DEMOS"
# 2. as a local LeRobot dataset (v3.0): observation.state = qpos+qvel (18), observation.environment_state = the rest (24)
[ -f "$DATASET/meta/fasa_export.json" ] || \
  .venv-lerobot/bin/fasa export-lerobot --task PickCube-v1 --demos "$DEMOS" --out "$DATASET"
# 3. LeRobot's training entry point. The U-Net at down_dims 64/128/256 (4.7 M parameters; LeRobot's default
#    512/1024/2048 is ~250 M), n_obs_steps 2, horizon 16, n_action_steps 8 as the project's policy, DDPM with 100
#    train timesteps; the environment state min-max normalized like the robot state (LeRobot's default mapping has
#    no ENV entry, which would leave it unnormalized). --num_workers=0: one core.
if [ -f "$RUN/checkpoints/last/pretrained_model/train_config.json" ]; then
  # a killed run goes on from its last checkpoint (save_freq 1000); --steps may change the length, and with it
  # the cosine schedule's (LeRobot rebuilds it from --steps and loads only its step count)
  .venv-lerobot/bin/lerobot-train --resume=true --config_path="$RUN/checkpoints/last/pretrained_model/train_config.json" \
    --steps="$STEPS"
else
  .venv-lerobot/bin/lerobot-train \
    --dataset.repo_id=local/PickCube-v1 --dataset.root="$DATASET" \
    --policy.type=diffusion --policy.device=cpu --policy.push_to_hub=false --wandb.enable=false \
    --policy.down_dims='[64,128,256]' --policy.n_obs_steps=2 --policy.horizon=16 --policy.n_action_steps=8 \
    --policy.noise_scheduler_type=DDPM --policy.num_train_timesteps=100 \
    --policy.normalization_mapping='{"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", "ACTION": "MIN_MAX"}' \
    --batch_size="$BATCH" --steps="$STEPS" --log_freq=100 --save_freq=1000 --eval_freq=0 --num_workers=0 \
    --seed=1000 --output_dir="$RUN"
fi
