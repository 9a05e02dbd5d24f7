"""What every closed-loop episode shares, whoever runs it: the record of its requests, the noise seed of each
request, and the reset to an env seed.

The evaluation harness (:func:`fasa.eval.rollout.run_episode`), the LeRobot adapter's episodes and the load
test's recordings all read these, so they live below all three rather than in the harness: an episode seeded
here is the same episode in each of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fasa.envs.base import EnvAdapter


def request_seed(episode_seed: int, request: int) -> int:
    """The sampler noise seed of one request: the same in every mode, so modes are paired."""
    return episode_seed * 10_000 + request


def as_adapter(env, uses_images: bool | None = None) -> EnvAdapter:
    """``env`` itself if it is an adapter; a ManiSkill3 gym env (``make_env``'s) wrapped in one."""
    if isinstance(env, EnvAdapter):
        return env
    from fasa.envs.maniskill import ManiSkillAdapter

    return ManiSkillAdapter(env, uses_images=uses_images)


def reset_episode(env, seed: int):
    """Reset a ManiSkill3 gym env to env seed ``seed`` with the scene rebuilt, as if the env were new
    (:func:`fasa.envs.maniskill.reset_scene`; an adapter's ``reset`` does this itself)."""
    from fasa.envs.maniskill import reset_scene

    return reset_scene(env, seed)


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
    delay: list[int] = field(default_factory=list)
    """Per request: the control steps from the request to its chunk (:mod:`fasa.request`)."""
    execution: list[str] = field(default_factory=list)
    """Per request: how its chunk ran (sync, naive or rtc)."""
    seam_jump: list[float | None] = field(default_factory=list)
    """Per request: ``|a - last|`` between the chunk's first executed action and the policy's action executed
    before it (None: the episode's first chunk; :func:`fasa.eval.rollout.seam`)."""
    chunk_change: list[float | None] = field(default_factory=list)
    """Per request: the mean ``|a_{j+1} - a_j|`` over the chunk's executed actions, the scale of seam_jump."""
    stall_steps: int = 0
    """Steps the robot held waiting for a chunk after the episode's first (--execution sync at a delay)."""
    startup_steps: int = 0
    """Steps the robot held waiting for the episode's first chunk (any execution at a delay)."""
    steps_to_success: int | None = None
    """The env steps up to and including the first successful one (None: never solved)."""

    def add_request(self, decision, steps: int, timing_ms: dict, sensed, retried: bool, probe=None) -> None:
        """Record one request: its denoiser calls, timings, the controller's decision and the sensed force."""
        self.steps.append(steps)
        self.latency_ms.append(timing_ms["total"])
        self.controller_us.append(timing_ms["controller"] * 1e3)
        if "encode" in timing_ms:  # absent where a timing has no encoder part of its own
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

    def add_timing(
        self, delay: int, execution: str, seam_jump: float | None = None, chunk_change: float | None = None
    ) -> None:
        """Record how the last request's chunk ran: its delay, the execution and its seam (see the fields)."""
        self.delay.append(int(delay))
        self.execution.append(execution)
        self.seam_jump.append(seam_jump)
        self.chunk_change.append(chunk_change)


__all__ = ["EpisodeRecord", "as_adapter", "request_seed", "reset_episode"]
