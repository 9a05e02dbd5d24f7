"""`fasa distill` without a simulator: a tiny consistency distillation of the shipped PickCube teachers on
demonstration windows in their shapes, its student sampled by the existing samplers, resumed bit for bit."""

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from fasa.errors import UsageError
from fasa.policies.checkpoint import MANIFEST_FILE, WEIGHTS_FILE
from fasa.policies.diffusion_policy import DiffusionPolicy
from fasa.policies.diffusion_policy.distill import (
    build_student,
    distill,
    load_teacher,
    student_config,
    trajectory_for,
)
from fasa.policies.diffusion_policy.distill_args import LOG_FILE, STATE_FILE, DistillArgs
from fasa.schedule_file import folder_sha256

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
UNET, DIT, FLOW = (CHECKPOINTS / name for name in ("PickCube-v1", "PickCube-v1-dit", "PickCube-v1-flow"))
TASK = "PickCube-v1"


def write_teacher_demos(root: Path, teacher: Path, episodes: int = 2, length: int = 12, seed: int = 0) -> Path:
    """Demonstrations in `fasa data`'s layout and the teacher's shapes (42-d state, 4-d actions), with the
    teacher's own demonstration record (planner request and seeds), so they read as its first ones."""
    record = json.loads((teacher / "config.json").read_text())["training"]["demo_meta"]
    rng = np.random.default_rng(seed)
    folder = root / TASK
    folder.mkdir(parents=True, exist_ok=True)
    with h5py.File(folder / "demos.h5", "w") as file:
        for index in range(episodes):
            group = file.create_group(f"traj_{index}")
            group["obs"] = np.cumsum(rng.normal(scale=0.1, size=(length + 1, 42)), axis=0).astype(np.float32)
            group["actions"] = np.clip(rng.normal(scale=0.5, size=(length, 4)), -1, 1).astype(np.float32)
    episodes_json = {"episodes": [{"episode_id": i, "success": True} for i in range(episodes)]}
    (folder / "demos.json").write_text(json.dumps(episodes_json))
    meta = {key: record[key] for key in ("request", "planned_seeds")} | {"file": "demos.h5", "converted": episodes}
    (folder / "meta.json").write_text(json.dumps(meta))
    return root


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_teacher_demos(tmp_path_factory.mktemp("demos"), UNET)


def tiny(teacher: Path, demos: Path, out: Path, **overrides) -> DistillArgs:
    settings = dict(
        teacher=teacher, demos=demos, out=out, num_demos=2, iterations=4, batch_size=4, warmup=2, ode_steps=10
    )
    return DistillArgs(**settings | {"checkpoint_every": 2, "log_every": 1} | overrides)


class Counting:
    """A denoiser that counts its calls."""

    def __init__(self, denoiser):
        self.denoiser, self.calls = denoiser, 0

    def __call__(self, *args):
        self.calls += 1
        return self.denoiser(*args)


def sample_counted(policy: DiffusionPolicy, calls: int) -> tuple[np.ndarray, int]:
    encoding = policy.encode(np.random.default_rng(0).normal(size=(2, 42)).astype(np.float32))
    counting = Counting(policy.denoiser)
    c = policy.config
    with torch.no_grad():
        sample = policy.sampler.sample(
            counting, (1, c.pred_horizon, c.act_dim), calls, condition=encoding.condition,
            generator=torch.Generator().manual_seed(1),
        )  # fmt: skip
    actions = policy.generate(encoding, calls, torch.Generator().manual_seed(1))
    assert np.allclose(policy.chunk_actions(sample), actions)  # generate samples as the sampler does
    return actions, counting.calls


@pytest.mark.slow
@pytest.mark.parametrize("teacher", [UNET, DIT, FLOW], ids=["unet", "dit", "flow"])
def test_a_tiny_distillation_gives_an_ordinary_checkpoint_that_samples_in_one_or_two_calls(demos, tmp_path, teacher):
    exported = distill(tiny(teacher, demos, tmp_path / "run"))
    assert exported == tmp_path / "run" / "policy"
    student = DiffusionPolicy.load(exported)
    expected = ("dpm", "sample") if teacher != FLOW else ("euler", "epsilon")
    assert (student.config.sampler, student.config.prediction_type, student.config.num_inference_steps) == (
        *expected,
        1,
    )
    assert student.config.denoiser == DiffusionPolicy.load(teacher).config.denoiser
    for calls in (1, 2):
        actions, made = sample_counted(student, calls)
        assert made == calls and actions.shape == (8, 4) and np.isfinite(actions).all()
    manifest = json.loads((exported / MANIFEST_FILE).read_text())
    assert manifest["teacher"]["weights_sha256"] == folder_sha256(teacher)
    assert manifest["iterations"] == 4 and manifest["distill_wall_time_s"] > 0
    assert manifest["commands"]["distill"].startswith(f"fasa distill --teacher {teacher} ")
    assert student.extra["distillation"]["teacher_sha256"] == folder_sha256(teacher)
    log = [json.loads(line) for line in (tmp_path / "run" / LOG_FILE).read_text().splitlines()]
    assert [entry["step"] for entry in log] == [1, 2, 3, 4] and all(np.isfinite(e["loss"]) for e in log)


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["traced", "onnxruntime"])
def test_the_student_runs_on_the_engines_as_it_does_eagerly(demos, tmp_path, engine):
    if engine == "onnxruntime":
        pytest.importorskip("onnxruntime")
    exported = distill(tiny(UNET, demos, tmp_path / "run", iterations=1))
    eager = DiffusionPolicy.load(exported)
    fast = DiffusionPolicy.load(exported, engine=engine)
    assert fast.engine == engine
    encoding = eager.encode(np.random.default_rng(0).normal(size=(2, 42)).astype(np.float32))
    for calls in (1, 2):
        expected = eager.generate(encoding, calls, torch.Generator().manual_seed(1))
        assert np.allclose(fast.generate(encoding, calls, torch.Generator().manual_seed(1)), expected, atol=1e-4)


def state_and_weights(run: Path) -> dict:
    return load_file(str(run / STATE_FILE)) | {
        f"policy.{k}": v for k, v in load_file(str(run / "policy" / WEIGHTS_FILE)).items()
    }


@pytest.mark.slow
@pytest.mark.parametrize("teacher", [UNET, FLOW], ids=["unet", "flow"])
def test_a_killed_distillation_resumes_from_its_last_save_to_the_weights_of_an_uninterrupted_one(
    demos, tmp_path, capsys, teacher
):
    whole = distill(tiny(teacher, demos, tmp_path / "whole"))
    resumed_run = tmp_path / "resumed"
    assert distill(tiny(teacher, demos, resumed_run), stop_after=2) is None
    assert not (resumed_run / "policy").exists()
    with (resumed_run / LOG_FILE).open("a") as log:  # killed after logging step 3, before its next save
        log.write(json.dumps({"step": 3, "loss": 1.0}) + "\n" + '{"step": 4, "lo')
    capsys.readouterr()
    resumed = distill(tiny(teacher, demos, resumed_run))
    assert f"resuming {resumed_run} at step 2/4" in capsys.readouterr().out
    expected, got = state_and_weights(whole.parent), state_and_weights(resumed.parent)
    assert expected.keys() == got.keys() and any(k.startswith("ema.") for k in got)
    differ = [key for key in expected if not torch.equal(expected[key], got[key])]
    assert not differ, f"{len(differ)} of {len(expected)} tensors differ, e.g. {differ[:3]}"
    log = [json.loads(line) for line in (resumed_run / LOG_FILE).read_text().splitlines()]
    assert [entry["step"] for entry in log] == [1, 2, 3, 4] and log[2]["loss"] != 1.0
    with pytest.raises(UsageError, match=r"other settings \(target_decay 0.95 -> 0.5\)"):
        distill(tiny(teacher, demos, resumed_run, target_decay=0.5))


@pytest.mark.parametrize("teacher", [UNET, DIT, FLOW], ids=["unet", "dit", "flow"])
def test_the_consistency_function_is_the_identity_at_the_clean_end_and_the_samplers_jump_at_one_call(teacher):
    policy = load_teacher(teacher)
    student = build_student(policy, 1)
    trajectory = trajectory_for(policy.config, 10)
    generator = torch.Generator().manual_seed(0)
    x = torch.randn((3, 16, 4), generator=generator)
    condition = torch.randn((3, 84), generator=generator)
    with torch.no_grad():
        at_start = trajectory.consistency(student.denoiser, x, torch.zeros(3, dtype=torch.long), condition)
        top = trajectory.consistency(student.denoiser, x, torch.full((3,), 10), condition)
        one_call = student.sampler.sample(student.denoiser, x.shape, 1, condition=condition, noise=x)
    assert torch.equal(at_start, x)  # f(x, t_min) = x
    # the student's 1-call sample is f at the noisy end of the grid (the sampler clips it to the actions' range)
    assert torch.allclose(one_call, student.objective.finish(top) if teacher != FLOW else top, atol=1e-6)


@pytest.mark.parametrize("teacher", [UNET, DIT])
def test_a_diffusion_student_predicts_the_clean_sample_with_dpm_solver_on_the_teachers_schedule(teacher):
    config = DiffusionPolicy.load(teacher).config
    student = student_config(config, 2)
    assert (student.prediction_type, student.sampler, student.num_inference_steps) == ("sample", "dpm", 2)
    same = ("num_train_timesteps", "beta_schedule", "clip_sample", "denoiser", "down_dims", "dit_width")
    assert all(getattr(student, name) == getattr(config, name) for name in same)


def test_bad_input_is_a_one_line_usage_error_naming_the_field(tmp_path):
    cases = [
        (dict(teacher=tmp_path / "missing"), "DistillArgs.teacher"),
        (dict(teacher=UNET, iterations=0), "DistillArgs.iterations must be >= 1"),
        (dict(teacher=UNET, calls=3), "DistillArgs.calls"),
        (dict(teacher=UNET, target_decay=1.0), "DistillArgs.target_decay"),
    ]
    for settings, message in cases:
        with pytest.raises(UsageError, match=message) as error:
            DistillArgs(**settings)
        assert "\n" not in str(error.value)


def test_an_ode_grid_off_the_teachers_timesteps_is_refused(tmp_path):
    with pytest.raises(UsageError, match=r"DistillArgs.ode_steps must divide the teacher's num_train_timesteps \(100"):
        distill(DistillArgs(teacher=UNET, ode_steps=30, out=tmp_path / "run"))
    assert not (tmp_path / "run").exists()


def test_demonstrations_other_than_the_teachers_are_refused(tmp_path):
    root = write_teacher_demos(tmp_path / "demos", UNET)
    meta_path = root / TASK / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["planned_seeds"] = [seed + 1000 for seed in meta["planned_seeds"]]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(UsageError, match="DistillArgs.demos: .* other demonstrations than the teacher"):
        distill(tiny(UNET, root, tmp_path / "run"))
    with pytest.raises(UsageError, match="no finished demonstrations"):
        distill(tiny(UNET, tmp_path / "nowhere", tmp_path / "run"))


def test_the_demonstrations_default_to_the_root_the_teachers_manifest_names():
    assert DistillArgs(teacher=UNET).demos_root() == Path("data/demos-300")  # its data command's --root
    assert DistillArgs(teacher=DIT).demos_root() == Path("data/demos")  # made at fasa data's default


@pytest.mark.slow
def test_the_command_line_names_a_missing_teacher_in_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "fasa", "distill", "--teacher", str(tmp_path / "missing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "DistillArgs.teacher" in result.stderr
