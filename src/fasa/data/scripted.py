"""Demonstrations from Meta-World's scripted experts, in the format :func:`fasa.data.demos.load_demos` reads.

For each env seed from ``start_seed`` on, the task's scripted expert (``metaworld.policies``)
drives a :class:`~fasa.envs.metaworld.MetaWorldAdapter` until the env reports success or the
episode reaches its horizon; only successful episodes are kept (the success filter), each
ending at its first successful step, until ``num_demos`` are kept. Actions are the expert's,
clipped to the action space [-1, 1] (what the env applies anyway); observations are the
adapter's state (the arm's joints, then Meta-World's 39-d vector), so a policy trained on them
reads the same vector in evaluation.

On disk, as ManiSkill3's converted sets: ``ROOT/TASK/scripted.state.h5`` (``traj_i/obs``
(L+1, 57), ``traj_i/actions`` (L, 4)), ``scripted.state.json`` (its episodes, with their env
seeds), and ``meta.json``, written last, with the request, the kept seeds and the expert's
success rate. Made in ``TASK.partial`` and renamed into place when complete; a finished set
with the same request is reused.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np

from fasa.data.store import demo_dir, fresh_work_dir, publish, reusable
from fasa.errors import UsageError

FILE_STEM = "scripted.state"


def record_episode(env, first, act) -> tuple[np.ndarray, np.ndarray, bool]:
    """An expert's episode from the frame ``first``: ``act()`` gives each next action (float32) until the env
    succeeds (the episode stops there) or ends; observations (L+1, D), actions (L, A), and whether it succeeded."""
    frames, actions = [first], []
    while True:
        action = act()
        step = env.step(action)
        frames.append(step.frame)
        actions.append(action)
        if step.success or step.done:
            return np.stack(frames).astype(np.float32), np.stack(actions).astype(np.float32), bool(step.success)


def expert_episode(env, expert, seed: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The expert's episode on ``seed``: observations (L+1, D), actions (L, A), and whether it succeeded."""
    first = env.reset(seed)

    def act() -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn when their gains exceed [-1, 1]
            return np.clip(np.asarray(expert.get_action(env.raw_observation), dtype=np.float32), -1.0, 1.0)

    return record_episode(env, first, act)


def generate_scripted_demos(
    task: str, num_demos: int, root: Path, start_seed: int = 0, max_attempts: int | None = None
) -> Path:
    """Make (or reuse) ``num_demos`` successful scripted-expert demonstrations of Meta-World ``task``."""
    import h5py

    from fasa.envs.metaworld import expert_policy, make_adapter
    from fasa.progress import progress

    if num_demos < 1:
        raise UsageError(f"num_demos must be >= 1, got {num_demos=}")
    target = demo_dir(root, task)
    request = {"env_id": task, "num_demos": num_demos, "start_seed": start_seed, "obs_mode": "state"}
    if reusable(target, request):
        return target
    max_attempts = max_attempts or max(20, 5 * num_demos)
    work = fresh_work_dir(target)
    started = time.time()
    env, expert = make_adapter(task), expert_policy(task)
    episodes, failed, seed = [], [], start_seed
    with (
        h5py.File(work / f"{FILE_STEM}.h5", "w") as file,
        progress(total=num_demos, desc=f"scripted expert {task}", unit="demo") as bar,
    ):
        while len(episodes) < num_demos:
            if seed - start_seed >= max_attempts:
                env.close()
                raise RuntimeError(
                    f"{task}: only {len(episodes)} of {num_demos} expert episodes succeeded in {max_attempts} seeds"
                )
            obs, actions, success = expert_episode(env, expert, seed)
            if success:
                index = len(episodes)
                group = file.create_group(f"traj_{index}")
                group.create_dataset("obs", data=obs)
                group.create_dataset("actions", data=actions)
                group.attrs["seed"] = seed
                episodes.append({"episode_id": index, "seed": seed, "success": True, "elapsed_steps": len(actions)})
                bar.update(1)
            else:
                failed.append(seed)
                bar.set_postfix(failed=len(failed))
            seed += 1
    env.close()
    info = {"env_id": task, "family": "metaworld", "obs_dim": int(obs.shape[1]), "act_dim": int(actions.shape[1])}
    (work / f"{FILE_STEM}.json").write_text(json.dumps({"env_info": info, "episodes": episodes}, indent=1) + "\n")
    attempted = seed - start_seed
    lengths = [ep["elapsed_steps"] for ep in episodes]
    meta = {
        "request": request,
        "family": "metaworld",
        "source": "Meta-World scripted expert (metaworld.policies.ENV_POLICY_MAP), success-filtered",
        "file": f"{FILE_STEM}.h5",
        "wall_time_s": round(time.time() - started, 1),
        "converted": len(episodes),
        "attempted": attempted,
        "expert_failures": len(failed),
        "failed_seeds": failed,
        "expert_success_rate": round(len(episodes) / attempted, 4),
        "kept_seeds": [ep["seed"] for ep in episodes],
        "mean_length": round(float(np.mean(lengths)), 1),
        "max_length": int(max(lengths)),
    }
    publish(work, target, meta)
    print(
        f"{task}: {len(episodes)} demonstrations ({len(failed)} expert failures of {attempted}, "
        f"mean length {meta['mean_length']}) in {meta['wall_time_s']} s -> {target}"
    )
    return target


__all__ = ["FILE_STEM", "expert_episode", "generate_scripted_demos"]
