"""The schedule file of `fasa tune`, read by every entry point: `fasa eval --schedule`, `fasa serve --schedule`,
``FASARuntime.from_schedule`` and the LeRobot adapter's ``wrap(policy, schedule=path)``.

The schedules here are written as a user (or `fasa tune`) writes them, for the shipped PickCube policy; the
foreign policy is the shipped PushCube one (other weights, same shapes of file)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fasa.errors import UsageError
from fasa.modes import mode_config, parse_mode, static_config
from fasa.paths import find_policy
from fasa.schedule_file import folder_sha256, module_sha256, read_schedule, tensors_sha256

PICK = find_policy("PickCube-v1")
PUSH = find_policy("PushCube-v1")
pytestmark = pytest.mark.skipif(PICK is None or PUSH is None, reason="needs the shipped PickCube and PushCube policies")


def schedule_for(folder: Path, path: Path, steps: int = 8, **changes) -> Path:
    data = {
        "fasa_schedule": 1,
        "mode": f"static-{steps}",
        "config": static_config(16, steps).to_dict(),
        "task": "PickCube-v1",
        "sampler": "ddim",
        "base_steps": 16,
        "policy": {"path": str(folder), "weights_sha256": folder_sha256(folder)},
        "evidence": {},
    }
    data.update(changes)
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def schedule(tmp_path) -> Path:
    return schedule_for(PICK, tmp_path / "schedule.json")


def test_a_schedule_reads_back_with_its_configuration(schedule):
    tuned = read_schedule(schedule)
    assert tuned.mode == "static-8" and tuned.sampler == "ddim" and tuned.base_steps == 16
    assert tuned.config == static_config(16, 8)
    assert mode_config(f"schedule:{schedule}", 16, None) == static_config(16, 8)
    assert parse_mode(f"schedule:{schedule}").kind == "schedule"
    with pytest.raises(UsageError, match="tuned at K=16, not K=100"):
        mode_config(f"schedule:{schedule}", 100, None)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"mode": None}, "'mode'"),
        ({"config": {"base_steps": 16, "mode": "sideways"}}, "'config'"),
        ({"config": "static-8"}, "'config'"),
        ({"base_steps": 10}, "'config' has base_steps 16"),
        ({"policy": {"weights_sha256": "abc"}}, "'policy.weights_sha256'"),
        ({"policy": None}, "'policy'"),
        ({"fasa_schedule": 2}, "'fasa_schedule'"),
        ({"sampler": 3}, "'sampler'"),
    ],
)
def test_a_malformed_schedule_is_one_line_naming_the_field(tmp_path, change, field):
    path = schedule_for(PICK, tmp_path / "bad.json")
    data = json.loads(path.read_text())
    for key, value in change.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    path.write_text(json.dumps(data))
    with pytest.raises(UsageError, match=field) as error:
        read_schedule(path)
    assert "\n" not in str(error.value) and str(path) in str(error.value)


def test_not_a_schedule_at_all(tmp_path):
    (tmp_path / "x.json").write_text("[1, 2")
    with pytest.raises(UsageError, match="not a readable JSON schedule"):
        read_schedule(tmp_path / "x.json")
    with pytest.raises(UsageError, match="schedule file not found"):
        read_schedule(tmp_path / "missing.json")


def test_the_weights_identity_is_the_same_from_the_file_and_from_the_loaded_module():
    from fasa.policies.diffusion_policy import DiffusionPolicy

    policy = DiffusionPolicy.load(PICK)
    assert module_sha256(policy) == folder_sha256(PICK) != folder_sha256(PUSH)
    policy.use_sampler("ddim", 16)
    policy.trace_for_inference()  # tracing keeps the parameters
    assert module_sha256(policy) == folder_sha256(PICK)
    # a single changed value changes it
    arrays = {"w": np.zeros(4, dtype=np.float32)}
    changed = {"w": np.array([0, 0, 1e-2, 0], dtype=np.float32)}
    assert tensors_sha256(arrays) != tensors_sha256(changed)


def test_the_runtime_runs_a_schedule_and_refuses_one_for_other_weights(schedule):
    from fasa.policies.diffusion_policy import DiffusionPolicy
    from fasa.runtime import FASARuntime

    policy = DiffusionPolicy.load(PICK)  # DDPM K=100 as loaded: from_schedule switches it to the schedule's
    runtime = FASARuntime.from_schedule(policy, schedule)
    assert runtime.config == static_config(16, 8)
    assert (policy.sampler_name, policy.base_steps) == ("ddim", 16)
    runtime.reset()
    result = runtime.act(np.zeros((policy.config.obs_horizon, 42), dtype=np.float32))
    assert result.steps == 8 and np.isfinite(result.actions).all()

    other = DiffusionPolicy.load(PUSH)
    with pytest.raises(UsageError, match="tuned for the weights of") as error:
        FASARuntime.from_schedule(other, schedule)
    message = str(error.value)
    assert folder_sha256(PICK)[:12] in message and folder_sha256(PUSH)[:12] in message and "\n" not in message
    assert FASARuntime.from_schedule(other, schedule, force=True).config == static_config(16, 8)
    # a policy that is not a torch module is identified by its checkpoint folder
    with pytest.raises(UsageError, match="tuned for the weights of"):
        FASARuntime.from_schedule(other, schedule, weights=PUSH)


class NumpyPolicy:
    """A FASAPolicy that is no torch module, sampling with ``sampler_name`` at K=16 (None: it names no sampler)."""

    base_steps = 16

    def __init__(self, sampler_name=None, base_steps=16):
        if sampler_name is not None:
            self.sampler_name = sampler_name
        self.base_steps = base_steps

    def encode(self, observation):
        from fasa import Encoding

        return Encoding(condition=None, qpos=np.zeros(3), qvel=np.zeros(3), vision=np.ones(4))

    def generate(self, encoding, num_steps, generator=None):
        return np.full((8, 4), float(num_steps))


def test_the_runtime_refuses_a_schedule_tuned_on_another_sampler_naming_both(schedule):
    from fasa.runtime import FASARuntime

    # the weights are PickCube's (the folder given), the sampler is not the schedule's ddim
    for policy, named in ((NumpyPolicy("dpm"), "'dpm'"), (NumpyPolicy(), "'own'")):
        with pytest.raises(UsageError, match="was tuned on sampler 'ddim'; NumpyPolicy samples with " + named) as error:
            FASARuntime.from_schedule(policy, schedule, weights=PICK)
        assert "has no use_sampler" in str(error.value) and "\n" not in str(error.value)
        runtime = FASARuntime.from_schedule(policy, schedule, weights=PICK, force=True)
        assert runtime.config == static_config(16, 8) and runtime.act(np.zeros(3)).steps == 8
    assert FASARuntime.from_schedule(NumpyPolicy("ddim"), schedule, weights=PICK).config == static_config(16, 8)

    class Stuck(NumpyPolicy):
        def use_sampler(self, name, base_steps):  # switches K but keeps its sampler
            self.base_steps = base_steps

    stuck = Stuck("ddpm", base_steps=100)
    with pytest.raises(UsageError, match="tuned on sampler 'ddim'; Stuck samples with 'ddpm' after use_sampler"):
        FASARuntime.from_schedule(stuck, schedule, weights=PICK)
    assert stuck.base_steps == 16


def test_the_runtime_checks_the_weights_where_the_policy_can_give_them(schedule):
    from fasa.runtime import FASARuntime

    policy = NumpyPolicy("ddim")
    with pytest.raises(UsageError, match="cannot identify the weights of NumpyPolicy .* weights=its checkpoint folder"):
        FASARuntime.from_schedule(policy, schedule)
    with pytest.raises(UsageError, match="tuned for the weights of") as error:
        FASARuntime.from_schedule(policy, schedule, weights=PUSH)
    assert folder_sha256(PUSH)[:12] in str(error.value) and str(PUSH) in str(error.value)
    assert FASARuntime.from_schedule(policy, schedule, force=True).config == static_config(16, 8)
    # K is the policy's own even when forced: the runtime scales FASA's range from it
    with pytest.raises(UsageError, match="tuned at K=16; NumpyPolicy samples at K=10"):
        FASARuntime.from_schedule(NumpyPolicy("ddim", base_steps=10), schedule, force=True)


def test_eval_runs_a_schedule_as_a_mode_and_refuses_a_foreign_one_before_any_episode(schedule, tmp_path):
    from fasa.eval.evaluate import EvalArgs, evaluate

    args = EvalArgs(task="PickCube-v1", policy=PICK, schedule=schedule, modes=("baseline",), episodes=1)
    assert args.modes == ("baseline", f"schedule:{schedule}")
    assert (args.sampler, args.base_steps) == ("ddim", 16)  # the schedule's own
    out = tmp_path / "push"
    with pytest.raises(UsageError, match="tuned for the weights of"):
        evaluate(EvalArgs(task="PushCube-v1", policy=PUSH, schedule=schedule, episodes=1, out=out))
    assert not out.exists()
    with pytest.raises(UsageError, match="was tuned on ddim K=16, not dpm K=16"):
        evaluate(EvalArgs(task="PickCube-v1", policy=PICK, schedule=schedule, sampler="dpm", episodes=1, out=out))
    assert not out.exists()


def test_serve_takes_a_schedule_and_refuses_a_foreign_one(schedule):
    from fasa.serve.serve_command import ServeArgs

    args = ServeArgs(policy=PICK, schedule=schedule)
    assert args.mode == f"schedule:{schedule}" and (args.sampler, args.base_steps) == ("ddim", 16)
    with pytest.raises(UsageError, match="tuned for the weights of"):
        ServeArgs(policy=PUSH, schedule=schedule)
    assert ServeArgs(policy=PUSH, schedule=schedule, force=True).mode == f"schedule:{schedule}"
    with pytest.raises(UsageError, match="tuned for the weights of"):
        ServeArgs(policy=PUSH, mode=f"schedule:{schedule}")  # the mode named directly is checked as well


def test_serve_loads_a_scheduled_service(schedule):
    from fasa.serve.server import load_service

    service = load_service(str(PICK), sampler="ddim", base_steps=16, mode=f"schedule:{schedule}", warm_up=False)
    assert service.config == static_config(16, 8)


def test_the_lerobot_wrapper_refuses_a_schedule_for_other_weights(schedule):
    """The check runs before LeRobot is needed: any torch module stands for a policy whose weights differ."""
    import torch

    from fasa.adapters.lerobot import wrap

    with pytest.raises(UsageError, match="tuned for the weights of"):
        wrap(torch.nn.Linear(3, 2), schedule=schedule)
    with pytest.raises(ValueError, match="config or schedule"):
        wrap(torch.nn.Linear(3, 2), static_config(16, 8), schedule=schedule)
