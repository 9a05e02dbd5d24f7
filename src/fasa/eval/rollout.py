"""Roll a FASA-driven policy through one ManiSkill3 episode and record every request."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fasa.envs.maniskill import finger_forces, flat_obs, split_rgb_obs
from fasa.runtime import FASARuntime


def _frame(obs, uses_images: bool):
    """What the policy keeps of one env step: the state vector, or (state, camera frame)."""
    if not uses_images:
        return flat_obs(obs)
    state, image = split_rgb_obs(obs)
    return state[0], image[0]


def _stack(frames, uses_images: bool):
    if not uses_images:
        return np.stack(frames)
    return {"state": np.stack([f[0] for f in frames]), "rgb": np.stack([f[1] for f in frames])}


ROLLOUT_VERSION = 2
"""How episodes are rolled out; run.json records it. 1 (runs without the field): one env
object reused across ``reset(seed=...)``, whose physics carried state from earlier episodes,
so an episode depended on what its worker ran before. 2: the scene is rebuilt at every reset,
so an episode is a function of (task, policy, mode, seed) alone."""


def reset_episode(env, seed: int):
    """Reset to env seed ``seed`` with the scene rebuilt, as if the env were new.

    A plain ``reset(seed=...)`` keeps the physics scene, whose solver state (contact caches,
    warm starts) leaks from one episode into the next; ``reconfigure`` builds a new one.
    """
    return env.reset(seed=seed, options={"reconfigure": True})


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
    encode_ms: list[float] = field(default_factory=list)
    """Per request: the policy's encoder forward (the image encoder of a visuomotor policy)."""
    s_min: list[float] = field(default_factory=list)
    s_max: list[float] = field(default_factory=list)
    motion_index: list[float] = field(default_factory=list)
    delta_vision: list[float | None] = field(default_factory=list)
    delta_force: list[float | None] = field(default_factory=list)
    force_norm: list[float] = field(default_factory=list)
    probe_cosine: list[float] = field(default_factory=list)
    probe_steps: list[int] = field(default_factory=list)
    """Per request of a probe mode: the probe's cosine and the step count it chose (``steps`` holds the calls)."""
    fallbacks: int = 0
    retries: int = 0
    """Requests whose first sample was not finite and were sampled again at max_steps."""


def run_episode(
    runtime: FASARuntime, env, seed: int, use_force: bool = True, stop_on_success: bool = True
) -> EpisodeRecord:
    """One episode on env seed ``seed``; stops at the first success (success_once is then known)."""
    import torch

    policy = runtime.policy
    horizon = policy.config.obs_horizon
    uses_images = getattr(policy.config, "uses_images", False)
    obs, _ = reset_episode(env, seed)
    frames = deque([_frame(obs, uses_images)] * horizon, maxlen=horizon)
    runtime.reset()
    record = EpisodeRecord(seed=seed, success=False, env_steps=0)
    done = False
    request = 0
    while not done:
        force = finger_forces(env)
        generator = torch.Generator().manual_seed(request_seed(seed, request))
        result = runtime.act(_stack(frames, uses_images), force=force if use_force else None, generator=generator)
        d = result.decision
        record.steps.append(result.steps)  # denoiser calls behind the actions (probe calls included)
        record.latency_ms.append(result.timing_ms["total"])
        record.controller_us.append(result.timing_ms["controller"] * 1e3)
        record.encode_ms.append(result.timing_ms["encode"])
        record.s_min.append(d.s_min)
        record.s_max.append(d.s_max)
        record.motion_index.append(d.motion_index)
        record.delta_vision.append(d.delta_vision)
        record.delta_force.append(d.delta_force)
        record.force_norm.append(float(np.linalg.norm(force)))
        record.fallbacks += int(d.fallback)
        record.retries += int(result.retried)
        if result.probe is not None:
            record.probe_cosine.append(result.probe.cosine)
            record.probe_steps.append(result.probe.steps)
        request += 1
        for action in result.actions:
            obs, _, terminated, truncated, info = env.step(action)
            frames.append(_frame(obs, uses_images))
            record.env_steps += 1
            if bool(np.asarray(info["success"]).any()):
                record.success = True
            done = bool(np.asarray(terminated).any() or np.asarray(truncated).any()) or (
                stop_on_success and record.success
            )
            if done:
                break
    return record
