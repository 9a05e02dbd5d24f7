"""The checkpoints shipped in checkpoints/: small, documented, sampling the recorded actions, and
working in the simulator."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fasa import FASAConfig, FASARuntime
from fasa.policies.diffusion_policy import DiffusionPolicy

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "model.safetensors").exists())
GOLDEN = Path(__file__).parent / "fixtures" / "shipped_actions.npz"
"""Each shipped policy's encoding of a fixed observation and its actions from it (written by
``python tests/test_shipped.py --write-golden``: only for a change meant to alter the numbers)."""
SAMPLERS = (("ddpm", 100), ("ddim", 16), ("ddim", 4))


def golden_observation(policy: DiffusionPolicy) -> np.ndarray | dict:
    c = policy.config
    rng = np.random.default_rng(1234)
    state = rng.normal(size=(c.obs_horizon, c.obs_dim)).astype(np.float32)
    if not c.uses_images:
        return state
    return {"state": state, "rgb": rng.integers(0, 256, (c.obs_horizon, c.image_size, c.image_size, 3), np.uint8)}


def golden_arrays(folder: Path) -> dict[str, np.ndarray]:
    """Encoding and actions of the policy in ``folder``, eager and traced, on one CPU thread."""
    arrays = {}
    for mode in ("eager", "traced"):
        policy = DiffusionPolicy.load(folder)
        if mode == "traced":
            policy.trace_for_inference()
        encoding = policy.encode(golden_observation(policy))
        arrays |= {f"{mode}/{name}": getattr(encoding, name) for name in ("qpos", "qvel", "vision")}
        arrays[f"{mode}/condition"] = encoding.condition.numpy()
        own = (policy.config.sampler, policy.config.num_inference_steps)
        samplers = [(n, k) for n, k in SAMPLERS if n in policy.objective.samplers]
        for name, steps in samplers + ([own] if own not in samplers else []):
            policy.use_sampler(name, steps)
            arrays[f"{mode}/{name}{steps}"] = policy.generate(encoding, steps, torch.Generator().manual_seed(0))
    return arrays


def numerics_environment() -> str:
    """What else decides the bits: float kernels differ between torch versions and CPU instruction sets."""
    return json.dumps({"torch": torch.__version__, "cpu": torch.backends.cpu.get_cpu_capability()})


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
    policy = DiffusionPolicy.load(folder)
    # the baseline is the policy's own: its sampler at its K (DDPM-100 for the U-Net, DPM-Solver++ 5 for dit)
    assert (baseline["sampler"], baseline["steps"]) == (policy.config.sampler, policy.config.num_inference_steps)
    assert baseline["env_seeds"][0] >= 1000 and 0.0 <= baseline["success_once"] <= 1.0
    if policy.config.tasks:  # a suite's policy: at least 50 held-out episodes on each of its tasks
        per_task = baseline["per_task"]
        assert list(per_task) == list(policy.config.tasks)
        assert all(result["episodes"] >= 50 for result in per_task.values())
        mean = sum(result["success_once"] for result in per_task.values()) / len(per_task)
        assert baseline["success_once"] == pytest.approx(mean)
    else:
        assert baseline["episodes"] >= 100
    assert policy.extra["fasa_stats"]["motion_std"] > 0


@pytest.mark.parametrize("task", SHIPPED)
def test_shipped_policies_sample_the_recorded_actions(task):
    # single-threaded, as conftest sets it: a reduction split over threads rounds differently
    assert torch.get_num_threads() == 1
    """Same observation, step count and seed: the same actions, bit for bit, eager and traced."""
    golden = np.load(GOLDEN)
    arrays = golden_arrays(CHECKPOINTS / task)
    assert {key for key in golden.files if key.startswith(f"{task}/")} == {f"{task}/{key}" for key in arrays}
    exact = str(golden["environment"]) == numerics_environment()
    for key, value in arrays.items():
        expected = golden[f"{task}/{key}"]
        assert value.dtype == expected.dtype and value.shape == expected.shape, key
        if exact:
            np.testing.assert_array_equal(value, expected, err_msg=f"{task} {key} changed")
        else:  # another torch or CPU: the bits may differ, the actions may not
            np.testing.assert_allclose(value, expected, atol=1e-3, err_msg=f"{task} {key} changed")


@pytest.mark.sim
def test_shipped_pickcube_policy_rolls_in_the_simulator(maniskill):
    from fasa.envs.maniskill import make_env
    from fasa.eval.rollout import run_episode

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


if __name__ == "__main__" and sys.argv[1:] == ["--write-golden"]:
    torch.set_num_threads(1)
    arrays = {f"{task}/{key}": value for task in SHIPPED for key, value in golden_arrays(CHECKPOINTS / task).items()}
    np.savez_compressed(GOLDEN, environment=np.array(numerics_environment()), **arrays)
    print(f"wrote {len(arrays)} arrays to {GOLDEN}")
