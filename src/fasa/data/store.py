"""The demonstration store: a task's folder of episodes, written so that only a finished set is ever found.

Both makers (ManiSkill3's motion planner in :mod:`fasa.data.demos`, Meta-World's scripted experts in
:mod:`fasa.data.scripted`) work in ``TARGET.partial`` and publish by writing ``meta.json`` last, then
renaming; :func:`reusable` recognizes a finished set made by the same request, and :func:`load_demos`
reads one back for training, calibration and the LeRobot export.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from fasa.errors import UsageError

DEFAULT_ROOT = Path("data/demos")
"""Where `fasa data` writes demonstrations (ROOT/TASK) and `fasa train`, `fasa calibrate` read them by default."""

META_FILE = "meta.json"


def demo_dir(root: Path, env_id: str) -> Path:
    return Path(root) / env_id


def reusable(target: Path, request: dict) -> bool:
    """True where ``target`` is a finished set made by ``request``; a different one is refused."""
    meta_path = target / META_FILE
    if not meta_path.exists():
        return False
    meta = json.loads(meta_path.read_text())
    if meta.get("request") != request:
        raise UsageError(
            f"{target} holds demonstrations made with {meta.get('request')}; "
            f"remove it or choose another --root for {request}"
        )
    print(f"reusing {meta['converted']} demonstrations in {target}")
    return True


def fresh_work_dir(target: Path) -> Path:
    """An empty TARGET.partial: a killed run leaves only this, which the next run redoes."""
    work = target.with_name(target.name + ".partial")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    return work


def publish(work: Path, target: Path, meta: dict) -> None:
    """meta.json last, then the rename: only a complete set ever sits at ``target``."""
    (work / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    shutil.rmtree(target, ignore_errors=True)
    work.rename(target)


def read_group(group) -> dict:
    import h5py

    return {k: read_group(v) if isinstance(v, h5py.Group) else np.asarray(v) for k, v in group.items()}


def load_demos(folder: Path) -> tuple[list[np.ndarray], list[np.ndarray], dict]:
    """The converted, successful episodes of a demo folder: per-episode obs (L+1, D) and actions (L, A)."""
    import h5py

    folder = Path(folder)
    meta_path = folder / META_FILE
    if not meta_path.exists():
        raise UsageError(f"{folder}: no finished demonstrations ({META_FILE} missing); run `fasa data` first")
    meta = json.loads(meta_path.read_text())
    episodes = json.loads((folder / meta["file"]).with_suffix(".json").read_text())["episodes"]
    observations, actions = [], []
    with h5py.File(folder / meta["file"], "r") as file:
        for episode in episodes:
            if not episode.get("success", True):
                continue
            group = file[f"traj_{episode['episode_id']}"]
            observations.append(np.asarray(group["obs"], dtype=np.float32))
            actions.append(np.asarray(group["actions"], dtype=np.float32))
    return observations, actions, meta
