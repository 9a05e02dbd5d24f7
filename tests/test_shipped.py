"""The checkpoints shipped in checkpoints/: small, documented, and working in the simulator."""

import json
from pathlib import Path

import numpy as np
import pytest

from fasa import FASAConfig, FASARuntime
from fasa.policies.diffusion_policy import DiffusionPolicy

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "model.safetensors").exists())


def test_pickcube_is_shipped():
    assert "PickCube-v1" in SHIPPED


@pytest.mark.parametrize("task", SHIPPED)
def test_checkpoint_is_small_and_has_a_manifest(task):
    folder = CHECKPOINTS / task
    assert (folder / "model.safetensors").stat().st_size <= 10 * 1024 * 1024
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest.get("name", manifest["task"]) == task
    assert {"data", "train", "baseline_eval"} <= set(manifest["commands"])
    baseline = manifest["baseline"]
    assert baseline["episodes"] >= 100 and baseline["steps"] == 100 and baseline["env_seeds"][0] >= 1000
    assert 0.0 <= baseline["success_once"] <= 1.0
    policy = DiffusionPolicy.load(folder)
    assert policy.extra["fasa_stats"]["motion_std"] > 0


@pytest.mark.sim
def test_shipped_pickcube_policy_rolls_in_the_simulator(maniskill):
    from fasa.bench.rollout import run_episode
    from fasa.envs.maniskill import make_env

    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1")
    policy.use_sampler("ddim", 8)  # a short episode at few steps keeps the suite fast
    env = make_env("PickCube-v1", max_episode_steps=24)
    start = np.asarray(env.reset(seed=1000)[0]).reshape(-1)[19:22]  # tcp position in PickCube's state
    record = run_episode(FASARuntime(policy, FASAConfig(base_steps=8)), env, seed=1000, stop_on_success=False)
    assert record.env_steps == 24 and len(record.steps) == 3
    assert all(1 <= s <= 8 for s in record.steps)
    # The policy moved the gripper: the tool-centre pose in the state changed.
    end = np.asarray(env.unwrapped.agent.tcp.pose.p).reshape(-1)
    assert np.linalg.norm(end - start) > 0.01
    env.close()
