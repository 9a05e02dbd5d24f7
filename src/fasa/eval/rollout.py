"""Roll a FASA-driven policy through one episode of any simulator family and record every request.

The env is an :class:`~fasa.envs.base.EnvAdapter` (a ManiSkill3 gym env is wrapped in one), so
ManiSkill3 and Meta-World episodes run through the same code. What an episode shares with the other code
that runs one (its record, its request seeds, its reset) lives in :mod:`fasa.episodes`.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from fasa.episodes import EpisodeRecord, as_adapter, request_seed
from fasa.runtime import FASARuntime, policy_option


def _stack(frames, uses_images: bool):
    if not uses_images:
        return np.stack(frames)
    return {"state": np.stack([f[0] for f in frames]), "rgb": np.stack([f[1] for f in frames])}


ROLLOUT_VERSION = 2
"""How episodes are rolled out; run.json records it. 1 (runs without the field): one env
object reused across ``reset(seed=...)``, whose physics carried state from earlier episodes,
so an episode depended on what its worker ran before. 2: the scene is rebuilt at every reset,
so an episode is a function of (task, policy, mode, seed) alone. Meta-World episodes have been
such a function since their first version, so they are rollout 2 as well."""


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
