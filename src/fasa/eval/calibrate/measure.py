"""Replaying recorded episodes request by request, and measuring each candidate's deviation from the K-step
chunk and the policy's own noise spread on them."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fasa.errors import UsageError
from fasa.modes import is_adaptive
from fasa.runtime import policy_option

# -- recorded episodes --------------------------------------------------------------------


@dataclass
class RecordedEpisode:
    seed: int
    """The env seed the episode was recorded on (its requests' noise seeds derive from it)."""
    observations: np.ndarray
    """(L + 1, obs_dim): the observation before each of the L recorded actions, and the last one."""


def _episode_seed(episode: dict) -> int | None:
    seed = episode.get("episode_seed", (episode.get("reset_kwargs") or {}).get("seed"))
    if isinstance(seed, list):  # a vectorized recorder writes one seed per sub-env
        seed = seed[0] if seed else None
    return None if seed is None else int(seed)


def load_recorded(folder: Path) -> tuple[list[RecordedEpisode], dict]:
    """The successful episodes of a `fasa data` folder with their env seeds, and the folder's meta.json."""
    import json

    from fasa.data.demos import load_demos

    observations, _, meta = load_demos(folder)
    index = json.loads((Path(folder) / meta["file"]).with_suffix(".json").read_text())
    # load_demos keeps the episodes that succeeded, in file order: the same filter gives their seeds
    kept = [episode for episode in index["episodes"] if episode.get("success", True)]
    seeds = [_episode_seed(episode) for episode in kept]
    if len(kept) != len(observations) or None in seeds:
        raise UsageError(f"{folder}: the episode index names no env seed (episode_seed) for every episode")
    meta = {**meta, "env_id": (meta.get("request") or {}).get("env_id") or index.get("env_info", {}).get("env_id")}
    return [RecordedEpisode(seed, obs) for seed, obs in zip(seeds, observations, strict=True)], meta


def request_observations(observations: np.ndarray, obs_horizon: int, act_horizon: int) -> Iterator[np.ndarray]:
    """The stacked observation of each request, as `fasa eval`'s rollout builds it.

    A request comes every ``act_horizon`` recorded steps while actions remain; it sees the last
    ``obs_horizon`` observations, the first one repeated before the episode's start.
    """
    for t in range(0, len(observations) - 1, act_horizon):
        yield observations[[max(0, t - obs_horizon + 1 + i) for i in range(obs_horizon)]]


# -- measurement --------------------------------------------------------------------------


@dataclass
class Trace:
    """One candidate's per-request record over all replayed requests."""

    steps: list[int] = field(default_factory=list)
    deviation: list[float] = field(default_factory=list)
    fallbacks: int = 0
    retries: int = 0


@dataclass
class Measurement:
    episode: list[int]
    """Per request: the index of its episode among the replayed ones."""
    noise_spread: list[float]
    traces: dict[str, Trace]


def _mean_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


class _Chunks:
    """One request's chunks by step count: same encoding, same noise, so a step count samples once."""

    def __init__(self, policy, encoding, seed: int) -> None:
        self.policy, self.encoding, self.seed = policy, encoding, seed
        self.cache: dict[int, np.ndarray] = {}

    def __call__(self, steps: int) -> np.ndarray:
        import torch

        if steps not in self.cache:
            generator = torch.Generator().manual_seed(self.seed)
            self.cache[steps] = self.policy.generate(self.encoding, steps, generator)
        return self.cache[steps]


def executed_actions(policy, episodes: list[RecordedEpisode]) -> int:
    """Actions a request executes (a request every that many recorded steps): the policy's ``action_shape``, else
    the length of the chunk it samples for the first request (one denoising step, as a rollout executes it whole)."""
    import torch

    shape = policy_option(policy, "action_shape")
    if shape is not None:
        return int(shape[0])
    first = episodes[0].observations[[0] * policy_option(policy, "obs_horizon")]
    return len(policy.generate(policy.encode(first), 1, torch.Generator().manual_seed(0)))


def measure(policy, episodes: list[RecordedEpisode], configs: dict, progress: bool = True) -> Measurement:
    """Replay ``episodes`` through ``policy`` (at its sampler and base_steps) for each candidate.

    ``configs``: candidate name -> its FASAConfig (a static-N one runs N steps on every request).
    """
    import torch

    from fasa.controller import FASAController
    from fasa.eval.rollout import request_seed
    from fasa.feedback import Feedback
    from fasa.probe import probed_sampling
    from fasa.progress import progress as progress_bar

    obs_horizon, act_horizon = policy_option(policy, "obs_horizon"), executed_actions(policy, episodes)
    k = policy.base_steps
    requests = sum(len(range(0, len(e.observations) - 1, act_horizon)) for e in episodes)
    adaptive = {name for name in configs if is_adaptive(name)}
    result = Measurement(episode=[], noise_spread=[], traces={name: Trace() for name in configs})
    bar = progress_bar(total=requests, desc="calibrate", unit="req", disable=not progress)
    for number, episode in enumerate(episodes):
        controllers = {name: FASAController(configs[name]) for name in adaptive}  # a new one is a reset
        stacks = request_observations(episode.observations, obs_horizon, act_horizon)
        for request, stack in enumerate(stacks):
            encoding = policy.encode(stack)
            seed = request_seed(episode.seed, request)
            chunk = _Chunks(policy, encoding, seed)
            # The second K-step chunk draws the noise that follows the reference's on the request's
            # generator: independent of it, and of every other request's (torch seeds only 32 bits,
            # so an offset seed could collide with another request's).
            generator = torch.Generator().manual_seed(seed)
            reference = chunk.cache[k] = policy.generate(encoding, k, generator)
            other = policy.generate(encoding, k, generator)
            result.episode.append(number)
            result.noise_spread.append(_mean_abs(other, reference))
            feedback = Feedback(qpos=encoding.qpos, qvel=encoding.qvel, vision=encoding.vision, force=None)
            for name, config in configs.items():
                trace = result.traces[name]
                if name in adaptive:
                    decision = controllers[name].step(feedback)
                    steps = decision.steps
                    trace.fallbacks += int(decision.fallback)
                else:
                    steps = config.max_steps
                # as FASARuntime does: the probe picks in the decided range, its calls are the cost
                probed = None
                if name in adaptive:
                    probed = probed_sampling(policy, config, encoding, decision, torch.Generator().manual_seed(seed))
                if probed is not None:
                    actions, steps = probed[0], probed[1].calls
                else:
                    actions = chunk(steps)
                if not np.isfinite(actions).all():
                    # as FASARuntime does: once more at max_steps from the same noise
                    trace.retries += 1
                    steps = config.max_steps
                    actions = chunk(steps)
                    if not np.isfinite(actions).all():
                        raise FloatingPointError(
                            f"{name}: non-finite actions at episode seed {episode.seed}, request {request}"
                        )
                trace.steps.append(steps)
                trace.deviation.append(_mean_abs(actions, reference))
            bar.update(1)
    bar.close()
    return result
