"""Roll a FASA-driven policy through one ManiSkill3 episode and record every request."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fasa.envs.maniskill import finger_forces, flat_obs
from fasa.runtime import FASARuntime


def request_seed(episode_seed: int, request: int) -> int:
    """The sampler noise seed of one request: the same in every mode, so modes are paired."""
    return episode_seed * 10_000 + request


@dataclass
class EpisodeRecord:
    seed: int
    success: bool
    """success_once: the task was solved at some step of the episode."""
    env_steps: int
    steps: list[int] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    """Per request: encoder + controller + denoising (the policy call only)."""
    controller_us: list[float] = field(default_factory=list)
    s_min: list[float] = field(default_factory=list)
    s_max: list[float] = field(default_factory=list)
    motion_index: list[float] = field(default_factory=list)
    delta_vision: list[float | None] = field(default_factory=list)
    delta_force: list[float | None] = field(default_factory=list)
    force_norm: list[float] = field(default_factory=list)
    fallbacks: int = 0


def run_episode(
    runtime: FASARuntime, env, seed: int, use_force: bool = True, stop_on_success: bool = True
) -> EpisodeRecord:
    """One episode on env seed ``seed``; stops at the first success (success_once is then known)."""
    import torch

    policy = runtime.policy
    horizon = policy.config.obs_horizon
    obs, _ = env.reset(seed=seed)
    frames = deque([flat_obs(obs)] * horizon, maxlen=horizon)
    runtime.reset()
    record = EpisodeRecord(seed=seed, success=False, env_steps=0)
    done = False
    request = 0
    while not done:
        force = finger_forces(env)
        generator = torch.Generator().manual_seed(request_seed(seed, request))
        result = runtime.act(np.stack(frames), force=force if use_force else None, generator=generator)
        d = result.decision
        record.steps.append(d.steps)
        record.latency_ms.append(result.timing_ms["total"])
        record.controller_us.append(result.timing_ms["controller"] * 1e3)
        record.s_min.append(d.s_min)
        record.s_max.append(d.s_max)
        record.motion_index.append(d.motion_index)
        record.delta_vision.append(d.delta_vision)
        record.delta_force.append(d.delta_force)
        record.force_norm.append(float(np.linalg.norm(force)))
        record.fallbacks += int(d.fallback)
        request += 1
        for action in result.actions:
            obs, _, terminated, truncated, info = env.step(action)
            frames.append(flat_obs(obs))
            record.env_steps += 1
            if bool(np.asarray(info["success"]).any()):
                record.success = True
            done = bool(np.asarray(terminated).any() or np.asarray(truncated).any()) or (
                stop_on_success and record.success
            )
            if done:
                break
    return record
