"""The checkpoints shipped in checkpoints/: small, documented, sampling the recorded actions, and
working in the simulator; the retired ones in legacy/checkpoints/ still load and sample theirs."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fasa import FASAConfig, FASARuntime
from fasa.io import weights_digest
from fasa.policies.diffusion_policy import DiffusionPolicy
from fasa.provenance import cpu_model

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
RETIRED_CHECKPOINTS = Path(__file__).resolve().parents[2] / "legacy" / "checkpoints"
RETIRED_PREFIX = "legacy/"
"""A retired checkpoint's name in the fixture: legacy/NAME for legacy/checkpoints/NAME."""
SHIPPED = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "model.safetensors").exists())
RETIRED = sorted(RETIRED_PREFIX + p.name for p in RETIRED_CHECKPOINTS.iterdir() if (p / "model.safetensors").exists())
GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "shipped_actions.npz"
"""Each policy's encoding of a fixed observation and its actions from it, with the weights' hash and the numerics
environment each was recorded with (JSON maps by name, ``weights`` and ``environment``). ``python
tests/unit/test_shipped.py --write-golden`` records the shipped checkpoints whose weights it lacks and keeps every other
entry; ``--write-golden NAME ...`` rewrites the named ones (only for a change meant to alter the numbers). A retired
checkpoint's entries are never rewritten by default: they are what those weights gave, and still must."""
SAMPLERS = (("ddpm", 100), ("ddim", 16), ("ddim", 4))


def checkpoint_folder(name: str) -> Path:
    """checkpoints/NAME, or legacy/checkpoints/NAME for a retired one (legacy/NAME)."""
    if name.startswith(RETIRED_PREFIX):
        return RETIRED_CHECKPOINTS / name.removeprefix(RETIRED_PREFIX)
    return CHECKPOINTS / name


def golden_index(golden) -> tuple[dict[str, str], dict[str, str]]:
    """The fixture's weights hash and numerics environment of each name."""
    return json.loads(str(golden["weights"])), json.loads(str(golden["environment"]))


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
    """What else decides the bits: float kernels differ between torch versions, CPU instruction sets and CPU
    models (an AMD and an Intel CPU that both run AVX512 kernels round some sums differently)."""
    return json.dumps(
        {"torch": torch.__version__, "cpu": torch.backends.cpu.get_cpu_capability(), "cpu_model": cpu_model()}
    )


def test_pickcube_is_shipped():
    assert "PickCube-v1" in SHIPPED


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED + RETIRED)
def test_checkpoint_is_small_and_has_a_manifest(name):
    folder = checkpoint_folder(name)
    task = folder.name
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


def test_every_shipped_and_retired_checkpoint_has_recorded_actions():
    weights, environments = golden_index(np.load(GOLDEN))
    assert set(weights) == set(environments) == set(SHIPPED + RETIRED)


@pytest.mark.slow
@pytest.mark.parametrize("task", SHIPPED + RETIRED)
def test_shipped_policies_sample_the_recorded_actions(task):
    # single-threaded, as conftest sets it: a reduction split over threads rounds differently
    assert torch.get_num_threads() == 1
    """Same observation, step count and seed: the same actions, bit for bit, eager and traced."""
    golden = np.load(GOLDEN)
    weights, environments = golden_index(golden)
    folder = checkpoint_folder(task)
    # the entries were recorded from these very weights (new weights need --write-golden, not a looser test)
    assert weights[task] == weights_digest(folder), f"{task}: the fixture recorded other weights"
    arrays = golden_arrays(folder)
    assert {key for key in golden.files if key.startswith(f"{task}/")} == {f"{task}/{key}" for key in arrays}
    exact = environments[task] == numerics_environment()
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


def write_golden(names: list[str]) -> None:
    """Record the named checkpoints (default: the shipped ones whose weights the fixture lacks), keeping the
    entries of every other checkpoint still in the tree as they are."""
    torch.set_num_threads(1)
    golden = np.load(GOLDEN)
    weights, environments = golden_index(golden)
    present = SHIPPED + RETIRED
    unknown = [name for name in names if name not in present]
    if unknown:
        sys.exit(f"--write-golden: no checkpoint named {unknown} (shipped: {SHIPPED}; retired: {RETIRED})")
    names = names or [n for n in SHIPPED if weights.get(n) != weights_digest(checkpoint_folder(n))]
    arrays = {
        key: golden[key]
        for key in golden.files
        if key not in ("weights", "environment") and _name_of(key) in present and _name_of(key) not in names
    }
    weights = {n: d for n, d in weights.items() if n in present}
    environments = {n: e for n, e in environments.items() if n in present}
    for name in names:
        folder = checkpoint_folder(name)
        arrays |= {f"{name}/{key}": value for key, value in golden_arrays(folder).items()}
        weights[name], environments[name] = weights_digest(folder), numerics_environment()
    np.savez_compressed(
        GOLDEN, weights=np.array(json.dumps(weights)), environment=np.array(json.dumps(environments)), **arrays
    )
    print(f"recorded {names or 'nothing new'}; {len(arrays)} arrays in {GOLDEN}")


def _name_of(key: str) -> str:
    """The checkpoint name of a fixture key: NAME/MODE/ARRAY, NAME possibly legacy/NAME."""
    return key.rsplit("/", 2)[0]


if __name__ == "__main__" and sys.argv[1:2] == ["--write-golden"]:
    write_golden(sys.argv[2:])
