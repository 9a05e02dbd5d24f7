"""Training windows for a Diffusion Policy: obs_horizon frames in, pred_horizon actions out."""

from __future__ import annotations

import numpy as np


def make_windows(
    observations: list[np.ndarray],
    actions: list[np.ndarray],
    obs_horizon: int,
    pred_horizon: int,
    act_horizon: int,
    delta_action_dims: int,
) -> tuple[np.ndarray, np.ndarray]:
    """All training windows of all episodes, as Diffusion Policy samples them.

    A window starting at ``s`` observes frames ``s .. s+obs_horizon-1`` and predicts actions
    ``s .. s+pred_horizon-1``. Windows may start ``obs_horizon-1`` steps before an episode
    (first frame and first action repeated) and run ``act_horizon-1`` past its end (padded
    with a 'stay' action: zero deltas, the gripper as last commanded).
    """
    all_obs, all_actions = [], []
    for obs, act in zip(observations, actions, strict=True):
        length = len(act)
        if len(obs) != length + 1:
            raise ValueError(f"an episode needs one more observation than actions, got {len(obs)} and {length}")
        stay = act[-1].copy()
        stay[:delta_action_dims] = 0.0
        for start in range(-(obs_horizon - 1), length - pred_horizon + act_horizon):
            frames = np.clip(np.arange(start, start + obs_horizon), 0, length)
            steps = np.arange(start, start + pred_horizon)
            chunk = act[np.clip(steps, 0, length - 1)].copy()
            chunk[steps >= length] = stay
            all_obs.append(obs[frames])
            all_actions.append(chunk)
    return np.stack(all_obs).astype(np.float32), np.stack(all_actions).astype(np.float32)
