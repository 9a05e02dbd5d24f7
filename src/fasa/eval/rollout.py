"""Roll a FASA-driven policy through one episode of any simulator family and record every request.

The env is an :class:`~fasa.envs.base.EnvAdapter` (a ManiSkill3 gym env is wrapped in one), so
ManiSkill3 and Meta-World episodes run through the same code.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fasa.envs.base import EnvAdapter
from fasa.runtime import FASARuntime, policy_option


def _stack(frames, uses_images: bool):
    if not uses_images:
        return np.stack(frames)
    return {"state": np.stack([f[0] for f in frames]), "rgb": np.stack([f[1] for f in frames])}


def as_adapter(env, uses_images: bool | None = None) -> EnvAdapter:
    """``env`` itself if it is an adapter; a ManiSkill3 gym env (``make_env``'s) wrapped in one."""
    if isinstance(env, EnvAdapter):
        return env
    from fasa.envs.maniskill import ManiSkillAdapter

    return ManiSkillAdapter(env, uses_images=uses_images)


ROLLOUT_VERSION = 2
"""How episodes are rolled out; run.json records it. 1 (runs without the field): one env
object reused across ``reset(seed=...)``, whose physics carried state from earlier episodes,
so an episode depended on what its worker ran before. 2: the scene is rebuilt at every reset,
so an episode is a function of (task, policy, mode, seed) alone. Meta-World episodes have been
such a function since their first version, so they are rollout 2 as well."""


def reset_episode(env, seed: int):
    """Reset a ManiSkill3 gym env to env seed ``seed`` with the scene rebuilt, as if the env were new
    (:func:`fasa.envs.maniskill.reset_scene`; an adapter's ``reset`` does this itself)."""
    from fasa.envs.maniskill import reset_scene

    return reset_scene(env, seed)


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

    def add_request(self, decision, steps: int, timing_ms: dict, sensed, retried: bool, probe=None) -> None:
        """Record one request: its denoiser calls, timings, the controller's decision and the sensed force."""
        self.steps.append(steps)
        self.latency_ms.append(timing_ms["total"])
        self.controller_us.append(timing_ms["controller"] * 1e3)
        if "encode" in timing_ms:  # a wrapped foreign policy times its chunk as a whole
            self.encode_ms.append(timing_ms["encode"])
        self.s_min.append(decision.s_min)
        self.s_max.append(decision.s_max)
        self.motion_index.append(decision.motion_index)
        self.delta_vision.append(decision.delta_vision)
        self.delta_force.append(decision.delta_force)
        self.force_norm.append(float(np.linalg.norm(sensed)) if sensed is not None else float("nan"))
        self.fallbacks += int(decision.fallback)
        self.retries += int(retried)
        if probe is not None:
            self.probe_cosine.append(probe.cosine)
            self.probe_steps.append(probe.steps)


def run_episode(
    runtime: FASARuntime, env, seed: int, use_force: bool = True, stop_on_success: bool = True
) -> EpisodeRecord:
    """One episode on env seed ``seed``; stops at the first success (success_once is then known).

    ``env``: an :class:`~fasa.envs.base.EnvAdapter`, or a ManiSkill3 gym env from ``make_env``.
    """
    import torch

    policy = runtime.policy
    horizon = policy_option(policy, "obs_horizon")  # FASAPolicy's optional members, with the harness's defaults
    uses_images = policy_option(policy, "uses_images")
    env = as_adapter(env, uses_images)
    first = env.reset(seed)
    frames = deque([first] * horizon, maxlen=horizon)
    runtime.reset()
    record = EpisodeRecord(seed=seed, success=False, env_steps=0)
    done = False
    request = 0
    while not done:
        sensed = env.force()  # recorded in every mode; the controller sees it only with use_force
        generator = torch.Generator().manual_seed(request_seed(seed, request))
        result = runtime.act(_stack(frames, uses_images), force=sensed if use_force else None, generator=generator)
        # denoiser calls behind the actions (probe calls included)
        record.add_request(result.decision, result.steps, result.timing_ms, sensed, result.retried, result.probe)
        request += 1
        for action in result.actions:
            step = env.step(action)
            frames.append(step.frame)
            record.env_steps += 1
            if step.success:
                record.success = True
            done = step.done or (stop_on_success and record.success)
            if done:
                break
    return record
