"""`fasa sweep`: experiment files as data, their plans, and a real sweep run end to end."""

import contextlib
import re
import subprocess
import sys
from pathlib import Path

import pytest
import tyro

from fasa.errors import UsageError
from fasa.eval.sweep import SweepArgs, load_experiment, parse_overrides, plan, sweep
from fasa.modes import parse_mode

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENTS = sorted((ROOT / "experiments").glob("*.toml"))


def planned(name: str, **overrides) -> list:
    return plan(load_experiment(ROOT / "experiments" / name), overrides)


def option(argv: tuple[str, ...], flag: str) -> list[str]:
    """The values after ``flag`` up to the next option."""
    start = argv.index(flag) + 1
    end = next((i for i in range(start, len(argv)) if argv[i].startswith("--")), len(argv))
    return list(argv[start:end])


@pytest.mark.slow
@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_planned_command_is_one_its_fasa_command_parses(path, monkeypatch):
    """A misspelt option or a mode the CLI does not know fails here, not an hour into a sweep."""
    from fasa.cli import _commands

    monkeypatch.chdir(ROOT)
    commands = _commands()
    runs = plan(load_experiment(path))
    assert runs
    for run in runs:
        if run.skipped or run.python != sys.executable:  # another venv's command (LeRobot's): its own tests
            continue
        _, cls = commands[run.argv[0]]
        # a bad option exits (SystemExit fails the test); what a command checks of files on disk is for when it runs
        with contextlib.suppress(UsageError):
            assert isinstance(tyro.cli(cls, args=list(run.argv[1:])), cls)
        if run.argv[0] == "eval":
            for mode in option(run.argv, "--modes"):
                parse_mode(mode)  # an unknown mode raises


def test_the_classes_experiment_asks_for_what_the_shell_script_did():
    runs = [r for r in planned("classes.toml") if r.argv[0] == "eval"]
    by_out = {option(r.argv, "--out")[0]: r.argv for r in runs}
    dit5, dit10 = by_out["results/eval/StackCube-v1-dit-dpm-5"], by_out["results/eval/StackCube-v1-dit-dpm-10"]

    def statics(argv: tuple[str, ...]) -> list[str]:
        return [m for m in option(argv, "--modes") if m[7:8].isdigit()]

    assert statics(dit5) == ["static-1", "static-2", "static-3"]
    assert statics(dit10) == ["static-1", "static-2", "static-3", "static-5"]
    adaptive = ["fasa", "fasa-plus", "fasa-force-free", "range-only", "step-only"]
    matches = ["static-match"] + [f"static-match:{mode}" for mode in adaptive[1:]]
    assert set(adaptive + matches) <= set(option(dit5, "--modes"))
    assert set(adaptive + matches) <= set(option(dit10, "--modes"))
    assert {"probe", "fasa-plus-probe"} <= set(option(by_out["results/eval/StackCube-v1-dit-dpm-5-probe"], "--modes"))
    assert statics(by_out["results/eval/PushCube-v1-flow-euler-10"]) == [f"static-{n}" for n in (1, 2, 3, 4, 6)]
    assert statics(by_out["results/eval/PushCube-v1-flow-euler-32"]) == [f"static-{n}" for n in (1, 2, 3, 4, 6, 10)]
    camera = [out for out in by_out if "rgb64" in out]
    assert camera == [
        "results/eval/PickCube-v1-rgb64-flow-euler-10-force-free",
        "results/eval/PickCube-v1-rgb64-flow-euler-32-force-free",
    ]
    assert option(by_out["results/eval/PushCube-v1-flow-euler-10-seeds1100"], "--seed") == ["1100"]
    assert len(runs) == 3 * 2 + 3 + 2 * 2 + 2 + 2 + 1


def test_the_camera_policys_other_modes_reuse_k10s_static_curve_at_k32():
    runs = {option(r.argv, "--out")[0]: option(r.argv, "--modes") for r in planned("classes-camera-all.toml")}
    k10, k32 = (runs[f"results/eval/PickCube-v1-rgb64-flow-euler-{k}"] for k in (10, 32))
    assert [m for m in k10 if m[7:8].isdigit()] == [f"static-{n}" for n in (1, 2, 3, 4, 6)]
    assert not [m for m in k32 if m[7:8].isdigit()]  # Euler's static-N does not depend on K
    measured = {"fasa", "fasa-force-free", "static-match", "static-match:fasa-force-free"}  # the force-free folders'
    assert not measured & set(k10 + k32)


def test_vars_are_overridden_per_run_and_from_the_command_line():
    probe = planned("probe.toml", tasks=["PickCube-v1", "StackCube-v1"], workers=1)
    ddim = [r.argv for r in probe if r.step == "probe"]
    assert [option(a, "--episodes") for a in ddim] == [["300"], ["100"]]  # StackCube's own count
    assert all(option(a, "--workers") == ["1"] for a in ddim)
    assert parse_overrides(("tasks=['a', 'b']", "workers=3", "out=some/where")) == {
        "tasks": ["a", "b"],
        "workers": 3,
        "out": "some/where",
    }


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "experiment.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[[step]]\ncommand = "eval"\nargz = {}\n', "step 1 (eval): unknown key 'argz'"),
        ('[[stepp]]\ncommand = "eval"\n', "unknown key 'stepp'"),
        ('description = "nothing"\n', "needs at least one [[step]]"),
        ('[[step]]\nname = "x"\n', "step 1 (x): needs command"),
        ("[[step]\n", "not valid TOML"),
        ('[[step]]\ncommand = "eval"\nargs = { task = "{tsak}" }\n', "step eval: unknown variable {tsak}"),
    ],
)
def test_a_bad_experiment_file_is_a_one_line_error_naming_what_is_wrong(tmp_path, text, message):
    with pytest.raises(UsageError, match=re.escape(message)):
        plan(load_experiment(write(tmp_path, text)))


def test_only_selects_steps_by_name_and_an_unknown_one_is_refused(tmp_path):
    path = write(tmp_path, '[[step]]\nname = "a"\ncommand = "bench"\n[[step]]\nname = "b"\ncommand = "bench"\n')
    assert [r.step for r in plan(load_experiment(path), only=("b",))] == ["b"]
    with pytest.raises(UsageError, match="--only 'c': no step of that name"):
        plan(load_experiment(path), only=("c",))


@pytest.mark.slow
def test_a_sweep_runs_its_real_commands_in_order_and_stops_at_a_failure(tmp_path):
    path = write(
        tmp_path,
        "[vars]\nk = 8\n"
        '[[step]]\nname = "synthetic"\ncommand = "bench"\nargs = { synthetic = true, base_steps = "{k}" }\n'
        '[[step]]\nname = "bad"\ncommand = "eval"\nargs = { episodes = 0 }\n'
        '[[step]]\nname = "after"\ncommand = "bench"\nargs = { synthetic = true }\n',
    )
    done = subprocess.run([sys.executable, "-m", "fasa", "sweep", str(path)], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 1
    assert "[1/3] fasa bench --synthetic --base-steps 8" in done.stdout and "[2/3]" in done.stdout
    assert "[3/3]" not in done.stdout  # stopped at the failed step
    assert "--episodes must be >= 1" in done.stderr and "fasa sweep: step bad exited 2" in done.stderr
    kept = subprocess.run(
        [sys.executable, "-m", "fasa", "sweep", str(path), "--keep-going"], capture_output=True, text=True, cwd=ROOT
    )
    assert kept.returncode == 1 and "[3/3]" in kept.stdout


def test_a_dry_run_prints_the_plan_and_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "ran"
    path = write(tmp_path, f'[[step]]\ncommand = "report"\nargs = {{ _ = ["{tmp_path}/*/"], out = "{marker}" }}\n')
    runs = sweep(SweepArgs(file=path, dry_run=True))
    assert len(runs) == 1 and not marker.exists()
    assert capsys.readouterr().out.strip() == f"fasa report --out {marker}"  # the pattern matched nothing


def test_a_step_can_run_another_experiment_with_its_positional_file_before_the_many_valued_set():
    # after --set's values the file would parse as one more of them: to_argv puts positional arguments first
    path = ROOT / "experiments/retrain-unet-long.toml"
    (knee,) = plan(load_experiment(path), only=("knee",))
    assert knee.argv[:2] == ("sweep", "experiments/knee.toml")
    args = tyro.cli(SweepArgs, args=list(knee.argv[1:]))
    assert args.file == Path("experiments/knee.toml") and "label=-knee" in args.set
    # the run it plans is experiments/knee.toml's, on the staged checkpoint, beside its other results
    (run,) = plan(load_experiment(ROOT / args.file), parse_overrides(args.set), only=args.only)
    assert option(run.argv, "--policy") == ["checkpoints/retrain-long/StackCube-v1"]
    assert option(run.argv, "--out") == ["results/recipe/retrain-long/StackCube-v1-knee-ddim-16"]
