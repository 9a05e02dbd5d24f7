"""One rule for the sampler and K a command runs a policy at (fasa.policies.loading.resolve): `fasa eval`,
`fasa serve`, `fasa tune`, `fasa ship` and `fasa calibrate` give the same --policy with the same options the same
sampler and K; and `fasa eval --schedule` records the schedule file's sha256 in run.json."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from fasa.errors import UsageError
from fasa.eval.evaluate import EvalArgs, evaluate
from fasa.paths import find_policy
from fasa.policies.loading import resolve
from fasa.serve.serve_command import ServeArgs

ROOT = Path(__file__).resolve().parents[2]
PICK = find_policy("PickCube-v1")
README_POLICY = "tests/fixtures/readme_policy.py:make_policy"
pytestmark = pytest.mark.skipif(PICK is None, reason="needs the shipped PickCube policy")


@pytest.fixture(scope="module")
def classes(tmp_path_factory):
    """Untrained dit and flow checkpoints for PickCube-v1's shapes (their own samplers: dpm K=5, euler K=10)."""
    torch = pytest.importorskip("torch")
    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
    from fasa.train import TrainArgs

    root = tmp_path_factory.mktemp("classes")
    folders = {"unet": PICK}
    for name in ("dit", "flow"):
        torch.manual_seed(0)
        fields = TrainArgs(policy_class=name, dit_width=16, dit_depth=1, dit_heads=2).policy_fields()
        policy = DiffusionPolicy(DiffusionPolicyConfig(obs_dim=42, act_dim=4, **fields))
        policy.save(root / name, extra={"training": {"task": "PickCube-v1", "policy_class": name}})
        folders[name] = root / name
    return folders


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from test_calibrate import policy_like_observations, write_recorded

    folder = tmp_path_factory.mktemp("demos") / "PickCube-v1"
    return write_recorded(folder, [(3, policy_like_observations(12, 0))])


@pytest.mark.parametrize(
    ("policy", "sampler", "base_steps", "expected"),
    [
        ("unet", None, None, ("ddpm", 100)),  # the policy's own
        ("dit", None, None, ("dpm", 5)),
        ("flow", None, None, ("euler", 10)),
        ("unet", "ddim", None, ("ddim", 16)),  # another sampler: its default K, not the policy's
        ("dit", "ddpm", None, ("ddpm", 100)),
        ("flow", None, 32, ("euler", 32)),
        ("dit", "ddim", 4, ("ddim", 4)),
    ],
)
def test_every_command_runs_a_policy_at_the_same_sampler_and_k(classes, demos, policy, sampler, base_steps, expected):
    from fasa.eval.calibrate import CalibrateArgs
    from fasa.eval.tune import TuneArgs

    folder = classes[policy]
    options = {"sampler": sampler, "base_steps": base_steps}
    resolved = resolve(folder, "fasa", sampler, base_steps)
    assert (resolved.sampler, resolved.base_steps) == expected
    evaluated = EvalArgs(policy=folder, **options)
    served = ServeArgs(policy=folder, **options)
    tuned = TuneArgs(policy=folder, **options)
    for args in (evaluated, served, tuned):
        assert (args.sampler, args.base_steps) == expected, type(args).__name__
    if sampler is not None:  # calibrate's own default sampler is ddim (its --help says so); K by the same rule
        calibrated = CalibrateArgs(policy=folder, demos=demos, **options)
        assert (calibrated.sampler, calibrated.base_steps) == expected


def test_ship_runs_the_baseline_at_what_the_rule_gives_a_policy_left_alone(classes):
    """`fasa ship` measures the baseline every command runs by default: the policy's own sampler and K."""
    for name, folder in classes.items():
        own = resolve(folder)
        assert (own.sampler, own.base_steps) == (EvalArgs(policy=folder).sampler, EvalArgs(policy=folder).base_steps)
        assert own.own == (own.sampler, own.base_steps), name


def test_a_policy_that_records_nothing_readable_gets_the_documented_defaults(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert (resolve(tmp_path).sampler, resolve(tmp_path).base_steps, resolve(tmp_path).own) == ("ddpm", 100, None)
    assert resolve(tmp_path, "fasa", "dpm").base_steps == 16


def test_a_schedule_gives_its_sampler_and_its_k_goes_with_its_sampler():
    assert (resolve(PICK, tuned=("ddim", 16)).sampler, resolve(PICK, tuned=("ddim", 16)).base_steps) == ("ddim", 16)
    assert resolve(PICK, "fasa", "dpm", tuned=("ddim", 16)).base_steps == 16  # dpm's default, not the schedule's
    assert resolve(PICK, "fasa", "ddpm", tuned=("ddim", 8)).base_steps == 100  # the policy's own K with its own
    assert resolve(PICK, "fasa", None, 4, tuned=("ddim", 8)).base_steps == 4


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"sampler": "heun"}, "--sampler must be one of ('ddpm', 'ddim', 'dpm', 'euler'), got 'heun'"),
        ({"sampler": "euler"}, "--sampler euler: "),
        ({"base_steps": 0}, "--base-steps must be >= 1, got 0"),
        ({"format": "onnx"}, "--policy-format must be one of ('fasa', 'python') for fasa serve, got 'onnx'"),
    ],
)
def test_a_bad_choice_is_one_line_naming_the_option(options, message):
    with pytest.raises(UsageError) as refused:
        resolve(PICK, **{"command": "fasa serve", "allowed": ("fasa", "python"), **options})
    assert message in str(refused.value) and "\n" not in str(refused.value)


def test_a_python_policy_runs_at_its_own_unless_it_can_change(monkeypatch):
    pytest.importorskip("torch")
    monkeypatch.chdir(ROOT)  # the fixture is named relative to the checkout
    own = resolve(README_POLICY, "python")
    assert (own.sampler, own.base_steps, own.own) == ("own", 10, ("own", 10))
    assert (ServeArgs(policy=README_POLICY, policy_format="python").base_steps, own.base_steps) == (10, 10)
    with pytest.raises(UsageError, match="samples with own K=10 and has no use_sampler to change that"):
        resolve(README_POLICY, "python", None, 4)


def test_a_lerobot_policy_on_another_sampler_starts_from_that_samplers_default_k(tmp_path):
    config = {"type": "diffusion", "input_features": {"observation.environment_state": {}}, "num_train_timesteps": 100}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert (resolve(tmp_path, "lerobot").sampler, resolve(tmp_path, "lerobot").base_steps) == ("ddpm", 100)
    assert EvalArgs(policy=tmp_path, policy_format="lerobot", sampler="ddim").base_steps == 16
    with pytest.raises(UsageError, match="--sampler dpm: a LeRobot DiffusionPolicy samples with ddpm, ddim"):
        resolve(tmp_path, "lerobot", "dpm")


@pytest.fixture
def tuned_schedule(tmp_path) -> Path:
    from test_schedule import schedule_for

    return schedule_for(PICK, tmp_path / "schedule.json")


def test_eval_records_the_schedule_files_sha256(tuned_schedule):
    digest = hashlib.sha256(tuned_schedule.read_bytes()).hexdigest()
    args = EvalArgs(policy=PICK, schedule=tuned_schedule, modes=("baseline",), episodes=1)
    assert args.request()["schedule_sha256"] == {f"schedule:{tuned_schedule}": digest}
    named = EvalArgs(policy=PICK, sampler="ddim", modes=("baseline", f"schedule:{tuned_schedule}"), episodes=1)
    assert named.request()["schedule_sha256"] == {f"schedule:{tuned_schedule}": digest}  # --modes names it too
    assert "schedule_sha256" not in EvalArgs(policy=PICK, episodes=1).request()  # other runs keep their run.json


def test_a_run_whose_schedule_file_changed_is_not_resumed(tuned_schedule, tmp_path):
    from test_schedule import schedule_for

    out = tmp_path / "run"
    args = EvalArgs(policy=PICK, schedule=tuned_schedule, modes=("baseline",), episodes=1, out=out)
    out.mkdir()
    (out / "run.json").write_text(json.dumps(args.request()))  # a run started on the file as it was
    schedule_for(PICK, tuned_schedule, steps=6)  # then the file was tuned again
    with pytest.raises(UsageError, match="resuming would mix two schedules") as refused:
        evaluate(args)
    assert "\n" not in str(refused.value) and not (out / "episodes.jsonl").exists()
