"""`fasa timing-costs denoiser-latency` and `ray-scaling`, and `fasa loadtest-record`: the measurement scripts as
commands, their options checked before anything runs, and the old scripts forwarding to them."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from fasa.cli import main

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["timing-costs", "denoiser-latency", "--calls", "0", "--policy", str(POLICY)], "--calls must be >= 1, got 0"),
        (["timing-costs", "denoiser-latency", "--policy", "/nonexistent/policy"], "no policy checkpoint"),
        (["timing-costs", "ray-scaling", "--episodes", "0", "--policy", str(POLICY)], "--episodes must be >= 1"),
        (["timing-costs", "ray-scaling", "--task", "Foo-v1"], "Foo-v1"),
        (["timing-costs", "ray-scaling", "--policy", "/nonexistent/policy"], "/nonexistent/policy"),
        (["loadtest-record", "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["loadtest-record", "--task", "Foo-v1"], "unknown task 'Foo-v1'"),
    ],
)
def test_bad_options_are_one_line_and_exit_2_before_anything_runs(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: ") and message in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["timing-costs", "denoiser-latency"], "Per-call latency at batch 1 of the shipped U-Net against the DiT"),
        (["timing-costs", "ray-scaling"], "How `fasa eval --backend ray` scales from 1 to 2 CPUs"),
        (["loadtest-record"], "Record the episodes `fasa loadtest` replays"),
    ],
)
def test_each_new_command_says_what_it_measures(argv, says, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    assert says in " ".join(capsys.readouterr().out.split())


def test_ray_scalings_eval_runs_are_the_ones_it_checked_first(tmp_path):
    """The `fasa eval` command line each run gets parses to the EvalArgs checked when the options were read."""
    import tyro

    from fasa.bench.ray_scaling import RayScalingArgs
    from fasa.eval.args import EvalArgs

    args = RayScalingArgs(policy=POLICY, episodes=3)
    for workers in (1, 2):
        argv = args.eval_argv(workers, tmp_path / "run")
        assert argv[0] == "eval"
        parsed = tyro.cli(EvalArgs, args=argv[1:])
        assert parsed.out == tmp_path / "run"
        assert parsed == dataclasses.replace(args.eval_args(workers), out=tmp_path / "run")
        assert (parsed.backend, parsed.workers, parsed.episodes) == ("ray", workers, 3)
        assert (parsed.sampler, parsed.base_steps, parsed.modes) == ("ddim", 8, ("baseline", "fasa"))


def test_the_recording_default_paths_follow_the_task():
    from fasa.serve.loadtest.record_command import LoadtestRecordArgs

    args = LoadtestRecordArgs(task="PushCube-v1")
    assert args.demos_dir == Path("data/demos-calibrate/PushCube-v1")
    assert args.out_path == Path("results/serve/episodes/PushCube-v1.npz")


@pytest.mark.slow
def test_the_old_denoiser_latency_script_times_the_three_denoisers(tmp_path):
    out = tmp_path / "latency.json"
    result = subprocess.run(
        [sys.executable, "scripts/denoiser_latency.py", "--calls", "2", "--rounds", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    written = json.loads(out.read_text())
    assert written == json.loads(result.stdout)
    assert (written["calls_per_round"], written["rounds"], written["torch_threads"]) == (2, 2, 1)
    assert written["policy"] == "checkpoints/PickCube-v1"
    assert written["command"] == (
        "fasa timing-costs denoiser-latency --policy checkpoints/PickCube-v1 --calls 2 --rounds 2"
    )
    denoisers = written["denoisers"]
    # the keys of the committed file, legacy/results/classes/denoiser_latency.json
    legacy = json.loads((ROOT / "legacy/results/classes/denoiser_latency.json").read_text())
    assert set(written) == set(legacy) | {"command"} and set(denoisers) == set(legacy["denoisers"])
    assert (
        denoisers["unet (shipped)"]["class"] == "ConditionalUnet1D"
        and denoisers["unet (shipped)"]["ratio_to_unet"] == 1
    )
    for name, row in denoisers.items():
        assert set(row) == set(legacy["denoisers"][name])
        assert row["median_ms_per_call"] >= row["min_ms_per_call"] > 0 and row["params_m"] > 0, name
        assert row["ratio_to_unet"] > 0
    assert {denoisers[n]["class"] for n in ("dit (ddpm, sample)", "dit (flow)")} == {"DiT"}
