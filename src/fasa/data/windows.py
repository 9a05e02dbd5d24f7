"""Training windows for a Diffusion Policy: obs_horizon frames in, pred_horizon actions out."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def window_indices(
    lengths: list[int], obs_horizon: int, pred_horizon: int, act_horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where every training window reads, as indices into the episodes laid end to end.

    Episode e has ``lengths[e]`` actions and one more frame. Returns ``frames`` (N,
    obs_horizon) into the concatenated frames, ``actions`` (N, pred_horizon) into the
    concatenated actions, and ``past_end`` (N, pred_horizon), true where a window runs past
    its episode's last action (those entries point at that last action).
    Indices let image windows gather frames at batch time instead of copying them.
    """
    frames, actions, past_end = [], [], []
    frame_offset = action_offset = 0
    for length in lengths:
        for start in range(-(obs_horizon - 1), length - pred_horizon + act_horizon):
            steps = np.arange(start, start + pred_horizon)
            frames.append(frame_offset + np.clip(np.arange(start, start + obs_horizon), 0, length))
            actions.append(action_offset + np.clip(steps, 0, length - 1))
            past_end.append(steps >= length)
        frame_offset += length + 1
        action_offset += length
    return np.array(frames), np.array(actions), np.array(past_end)


def action_chunks(
    actions: list[np.ndarray], action_index: np.ndarray, past_end: np.ndarray, delta_action_dims: int
) -> np.ndarray:
    """The windows' action chunks; past an episode's end a 'stay' action: zero deltas, the
    gripper as last commanded."""
    chunks = np.concatenate(actions)[action_index].astype(np.float32)
    chunks[..., :delta_action_dims][past_end] = 0.0
    return chunks


@dataclass(frozen=True)
class Batch:
    """A batch of training windows (B = batch size, T = obs_horizon, H = pred_horizon)."""

    obs: torch.Tensor
    """Observed states (B, T, obs_dim)."""
    actions: torch.Tensor
    """Action chunks (B, H, act_dim)."""
    frames: torch.Tensor | None = None
    """uint8 camera frames (B, T, height, width, 3) of a visuomotor policy."""
    targets: torch.Tensor | None = None
    """Per observed frame, what an auxiliary head regresses (B, T, k)."""


class WindowBatches:
    """Every training window of a set of episodes, and random batches of them.

    A window starting at ``s`` observes frames ``s .. s+obs_horizon-1`` and predicts actions
    ``s .. s+pred_horizon-1``. Windows may start ``obs_horizon-1`` steps before an episode
    (first frame and first action repeated) and run ``act_horizon-1`` past its end (padded
    with a 'stay' action: zero deltas, the gripper as last commanded), as Diffusion Policy samples them.

    ``observations``: per episode (L+1, obs_dim); ``actions``: per episode (L, act_dim);
    ``frames``: per episode uint8 (L+1, height, width, 3); ``targets``: per frame of all episodes
    laid end to end (sum(L+1), k). States and actions of the windows are small and materialized;
    frames are gathered per batch, so an image set is held once.
    """

    def __init__(
        self,
        observations: list[np.ndarray],
        actions: list[np.ndarray],
        obs_horizon: int,
        pred_horizon: int,
        act_horizon: int,
        delta_action_dims: int,
        frames: list[np.ndarray] | None = None,
        targets: np.ndarray | None = None,
    ) -> None:
        for index, (obs, act) in enumerate(zip(observations, actions, strict=True)):
            if len(obs) != len(act) + 1:
                raise ValueError(
                    f"episode {index} needs one more observation than actions, got {len(obs)} and {len(act)}"
                )
            if frames is not None and len(frames[index]) != len(obs):
                raise ValueError(f"episode {index} has {len(frames[index])} camera frames for {len(obs)} states")
        frame_index, action_index, past_end = window_indices(
            [len(a) for a in actions], obs_horizon, pred_horizon, act_horizon
        )
        self.obs = torch.from_numpy(np.concatenate(observations)[frame_index])
        self.actions = torch.from_numpy(action_chunks(actions, action_index, past_end, delta_action_dims))
        self.frames = torch.from_numpy(np.concatenate(frames)) if frames is not None else None
        self.targets = torch.from_numpy(targets[frame_index]) if targets is not None else None
        self.frame_index = torch.from_numpy(frame_index)

    def __len__(self) -> int:
        return len(self.obs)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` windows drawn uniformly with replacement (from torch's global generator by default)."""
        index = torch.randint(0, len(self.obs), (batch_size,), generator=generator)
        return Batch(
            obs=self.obs[index],
            actions=self.actions[index],
            frames=self.frames[self.frame_index[index]] if self.frames is not None else None,
            targets=self.targets[index] if self.targets is not None else None,
        )
