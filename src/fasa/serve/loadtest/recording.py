"""The episodes `fasa loadtest` replays: recorded once in the simulator, saved as one npz, loaded by every robot.

A recording holds demonstration episodes as a robot would send them: per action request the observation
window (``obs_horizon`` frames, the first frame repeated at the episode's start, as ``fasa eval`` stacks
them) and the fingers' contact forces, replayed in the real simulator from the motion-planned demonstrations
(``fasa data``), which record no forces themselves.
"""

from __future__ import annotations

import json
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fasa.errors import UsageError

RECORDING_FORMAT = 1


@dataclass
class Episode:
    seed: int
    """The env seed of the demonstration (request seeds derive from it)."""
    state: np.ndarray
    """(requests, obs_horizon, obs_dim) float32."""
    force: np.ndarray
    """(requests, 6) float64, newtons."""
    rgb: np.ndarray | None = None
    """(requests, obs_horizon, H, W, 3) uint8, for a camera policy."""

    def __len__(self) -> int:
        return len(self.state)


def save_episodes(path: Path, episodes: list[Episode], meta: dict) -> None:
    """Episodes as one compressed npz (written to a temporary name first, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "format": np.array(RECORDING_FORMAT),
        "meta": np.array(json.dumps(meta)),
        "seed": np.array([e.seed for e in episodes], dtype=np.int64),
        "length": np.array([len(e) for e in episodes], dtype=np.int64),
        "state": np.concatenate([e.state for e in episodes]).astype(np.float32),
        "force": np.concatenate([e.force for e in episodes]).astype(np.float64),
    }
    if episodes and episodes[0].rgb is not None:
        arrays["rgb"] = np.concatenate([e.rgb for e in episodes]).astype(np.uint8)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_episodes(path: Path) -> tuple[list[Episode], dict]:
    """The episodes of a recording and its metadata; a missing or foreign file is a UsageError."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no recording (make one with fasa loadtest-record)")
    try:
        data = np.load(path, allow_pickle=False)  # never unpickle
        if int(data["format"]) != RECORDING_FORMAT:
            raise UsageError(f"{path}: recording format {int(data['format'])}, expected {RECORDING_FORMAT}")
        meta = json.loads(str(data["meta"]))
        bounds = np.cumsum(np.concatenate([[0], data["length"]]))
        state, force = data["state"], data["force"]
        rgb = data["rgb"] if "rgb" in data.files else None
        episodes = [
            Episode(seed=int(seed), state=state[a:b], force=force[a:b], rgb=None if rgb is None else rgb[a:b])
            for seed, a, b in zip(data["seed"], bounds[:-1], bounds[1:], strict=True)
        ]
    except (KeyError, ValueError, OSError) as error:
        raise UsageError(f"{path}: not a fasa loadtest recording ({error})") from None
    return episodes, meta


def record_episodes(
    demos: Path, task: str, obs_horizon: int, act_horizon: int, episodes: int | None = None
) -> tuple[list[Episode], dict]:
    """Replay ``fasa data`` demonstrations in the simulator, one request every ``act_horizon`` steps.

    Each demonstration's actions run open-loop from its own env seed (scene rebuilt at reset,
    as in ``fasa eval``); at every request the last ``obs_horizon`` state observations and the
    fingers' contact forces are kept.
    """
    from fasa.data.demos import META_FILE, load_demos
    from fasa.envs.maniskill import finger_forces, flat_obs, make_env
    from fasa.episodes import reset_episode

    demos = Path(demos)
    _, actions, meta = load_demos(demos)
    listing = json.loads((demos / meta["file"]).with_suffix(".json").read_text())["episodes"]
    seeds = [int(e["episode_seed"]) for e in listing if e.get("success", True)]
    if episodes is not None:
        seeds, actions = seeds[:episodes], actions[:episodes]
    env = make_env(task)
    recorded, successes = [], 0
    try:
        for seed, chunk in zip(seeds, actions, strict=True):
            obs, _ = reset_episode(env, seed)
            frames = deque([flat_obs(obs)] * obs_horizon, maxlen=obs_horizon)
            states, forces, success = [], [], False
            for step, action in enumerate(chunk):
                if step % act_horizon == 0:
                    states.append(np.stack(frames))
                    forces.append(finger_forces(env))
                obs, _, terminated, truncated, info = env.step(action)
                frames.append(flat_obs(obs))
                success = success or bool(np.asarray(info["success"]).any())
                if bool(np.asarray(terminated).any() or np.asarray(truncated).any()):
                    break
            successes += success
            recorded.append(Episode(seed=seed, state=np.stack(states), force=np.stack(forces)))
    finally:
        env.close()
    info = {
        "task": task,
        "demos": str(demos),
        "demo_request": json.loads((demos / META_FILE).read_text()).get("request"),
        "obs_horizon": obs_horizon,
        "act_horizon": act_horizon,
        "episodes": len(recorded),
        "requests": int(sum(len(e) for e in recorded)),
        "replay_successes": int(successes),
        "how": "demonstration actions replayed open-loop in ManiSkill3 from each episode's seed; "
        "per request the last obs_horizon state observations and finger_forces(env)",
    }
    return recorded, info


__all__ = ["RECORDING_FORMAT", "Episode", "load_episodes", "record_episodes", "save_episodes"]
