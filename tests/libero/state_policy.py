"""A small state policy for LIBERO tests, written against the README's protocol (``base_steps``, ``encode``,
``generate``): a fixed random MLP denoiser on the robot's part of the state (joints, velocities, end-effector pose:
the first 25 entries, the same length in every LIBERO task) and a real DDIM sampler. It solves nothing; it lets
``fasa eval`` run a LIBERO episode end to end without a trained checkpoint.

``fasa eval --task libero_spatial/0 --policy-format python --policy tests/libero/state_policy.py:make_policy``
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fasa import Encoding, ProprioNormalizer
from fasa.sampling import DiffusersSampler, make_scheduler

ROBOT_DIM = 25
JOINTS = 9
HORIZON, ACTION_DIM = 8, 7


class Denoiser(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(HORIZON * ACTION_DIM + 1 + ROBOT_DIM, 64), nn.Mish(), nn.Linear(64, HORIZON * ACTION_DIM)
        )

    def forward(self, x: torch.Tensor, t: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(t, dtype=torch.float32).reshape(-1, 1).expand(x.shape[0], 1) / 100.0
        return self.net(torch.cat([x.reshape(x.shape[0], -1), t, condition], dim=-1)).reshape(x.shape)


class LiberoStatePolicy:
    base_steps = 10

    def __init__(self) -> None:
        torch.manual_seed(0)
        self.denoiser = Denoiser().eval()
        self.normalizer = ProprioNormalizer(
            qpos_mean=np.zeros(JOINTS), qpos_std=np.ones(JOINTS), qvel_mean=np.zeros(JOINTS), qvel_std=np.ones(JOINTS)
        )
        self.sampler = DiffusersSampler(
            make_scheduler("ddim", num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
        )

    def encode(self, observation) -> Encoding:
        state = np.asarray(observation, dtype=np.float32).reshape(-1)
        qpos, qvel = self.normalizer.normalize(state[:JOINTS], state[JOINTS : 2 * JOINTS])
        condition = torch.as_tensor(state[:ROBOT_DIM])[None]
        return Encoding(condition=condition, qpos=qpos, qvel=qvel, vision=state[2 * JOINTS :].astype(np.float64))

    @torch.inference_mode()
    def generate(self, encoding, num_steps, generator=None) -> np.ndarray:
        chunk = self.sampler.sample(
            self.denoiser,
            (1, HORIZON, ACTION_DIM),
            num_steps=num_steps,
            condition=encoding.condition,
            generator=generator,
        )
        return 0.2 * torch.tanh(chunk[0]).numpy()  # small moves: the arm stays clear of the table


def make_policy() -> LiberoStatePolicy:
    return LiberoStatePolicy()
