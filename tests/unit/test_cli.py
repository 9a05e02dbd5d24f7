import json
import subprocess
import sys

import pytest

from fasa.cli import main


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for command in ("bench", "data", "train", "eval", "ship", "timing", "report", "export-lerobot"):
        assert command in out


def test_bench_synthetic_prints_a_schedule(capsys):
    main(["bench", "--synthetic", "--base-steps", "20"])
    out = capsys.readouterr().out
    assert "K = 20" in out and "step ratio vs K" in out
    assert out.strip().splitlines()[-1].split()[-1] == "1.00"  # the baseline column


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--modes", "baseline", "turbo"], "unknown mode 'turbo'"),
        (["eval", "--modes", "baseline", "static-match:fasa-plus"], "needs fasa-plus"),
        (["eval", "--task", "Foo-v1"], "unknown task 'Foo-v1'"),
        (["eval", "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["eval", "--max-episode-steps", "101"], "must be in [1, 100] (the task's horizon), got 101"),
        (["report", "results/eval", "--block", "a b"], "--block must be letters"),
        (["eval", "--policy", "/nonexistent/policy", "--episodes", "1"], "no policy checkpoint"),
        (["bench", "--task", "Foo-v1"], "unknown task 'Foo-v1'"),
        (["timing", "--num-steps", "0"], "--num-steps and --repeats must be >= 1"),
        (["report", "/nonexistent/run"], "not a folder"),
        (["ship", "--run", "/nonexistent/run"], "no trained policy"),
        (["ship", "--task", "Foo-v1"], "unknown task"),
        (["data", "--obs-mode", "depth"], "--obs-mode must be state or rgb"),
        (["export-lerobot", "--demos", "/nonexistent/demos"], "no finished demonstrations"),
        (["export-lerobot", "--fps", "0"], "need --fps >= 1"),
        (["eval", "--policy-format", "onnx"], "--policy-format must be one of"),
        (["eval", "--policy-format", "lerobot"], "--policy-format lerobot needs --policy"),
        (["eval", "--policy-format", "lerobot", "--policy", "/nonexistent/lr"], "no LeRobot policy here"),
    ],
)
def test_user_errors_are_one_line_and_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: ") and message in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def test_a_foreign_policy_folder_is_named(tmp_path, capsys):
    (tmp_path / "model.safetensors").write_bytes(b"not weights")
    (tmp_path / "config.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(SystemExit):
        main(["eval", "--policy", str(tmp_path), "--episodes", "1", "--out", str(tmp_path / "out")])
    assert "not a fasa policy checkpoint" in capsys.readouterr().err


def test_report_on_a_folder_without_runs(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["report", str(tmp_path)])
    assert exit_info.value.code == 2 and "holds a summary.json" in capsys.readouterr().err


def _imports_torch(code: str) -> bool:
    probe = f"import sys\n{code}\nprint('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.slow
def test_the_light_commands_load_no_torch(tmp_path):
    from pathlib import Path

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "eval_small"
    assert not _imports_torch("import fasa.cli")
    assert not _imports_torch("from fasa.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass")
    assert not _imports_torch("from fasa.cli import main\nmain(['bench', '--synthetic'])")
    assert not _imports_torch(f"from fasa.cli import main\nmain(['report', '{fixture}', '--out', '{tmp_path}'])")


@pytest.mark.sim
def test_bench_runs_the_shipped_policy_on_two_workers(maniskill, tmp_path, capsys):
    """`fasa bench` as the README runs it (two worker processes), on a tiny budget."""
    out = tmp_path / "bench"
    main(["bench", "--episodes", "2", "--base-steps", "3", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["workers"] == 2 and summary["sampler"] == "ddim" and summary["base_steps"] == 3
    assert set(summary["modes"]) == {"baseline", "fasa"} and summary["modes"]["baseline"]["mean_steps"] == 3.0
    assert "per-episode traces and summary.json" in capsys.readouterr().out


def test_bench_adds_the_sweeps_fastest_kept_schedules(tmp_path, monkeypatch):
    from fasa.cli import bench_modes
    from fasa.eval.summary import summarize

    # a committed sweep under ./results/knee: static-4 and fasa-plus[min=3] keep the baseline's 3/4
    def line(mode, episode, success):
        steps = {"baseline": [16], "static-4": [4], "static-2": [2], "fasa-plus[min=3]": [5]}[mode]
        return {
            "mode": mode,
            "episode": episode,
            "seed": 1000 + episode,
            "success": success,
            "env_steps": 1,
            "steps": steps,
            "latency_ms": [1.0],
            "controller_us": [1.0],
            "static_steps": None,
        }

    modes = ["baseline", "static-2", "static-4", "fasa-plus[min=3]"]
    lines = [line(m, i, i != 0 and not (m == "static-2" and i % 2)) for m in modes for i in range(40)]
    run = {
        "task": "PickCube-v1",
        "policy": "p",
        "sampler": "ddim",
        "base_steps": 16,
        "episodes": 40,
        "seed": 1000,
        "modes": modes,
    }
    sweep = tmp_path / "results" / "knee" / "PickCube-v1-ddim-16"
    sweep.mkdir(parents=True)
    (sweep / "summary.json").write_text(json.dumps(summarize(lines, run)))
    (sweep / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    monkeypatch.chdir(tmp_path)
    chosen, source = bench_modes("PickCube-v1", "ddim", 16)
    assert chosen == ("baseline", "fasa", "static-4", "fasa-plus[min=3]")
    assert source is not None
    assert bench_modes("PickCube-v1", "ddim", 8)[0] == ("baseline", "fasa")  # no sweep at that K


def test_a_policy_for_another_task_is_refused_before_anything_runs(tmp_path, capsys):
    from pathlib import Path

    policy = Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1"
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--task", "PushCube-v1", "--policy", str(policy), "--episodes", "1", "--out", str(out)])
    assert exit_info.value.code == 2 and "is a policy for PickCube-v1, not PushCube-v1" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    ("mode", "message"), [("fasa-plus[min=0]", "min_steps must be an int >= 1"), ("static-200", "train timesteps")]
)
def test_a_mode_the_policy_cannot_run_leaves_no_run_folder(mode, message, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        main(["eval", "--modes", "baseline", mode, "--episodes", "1", "--out", str(out)])
    assert message in capsys.readouterr().err and not out.exists()


def test_report_refuses_an_unknown_mode_and_a_document_without_markers(tmp_path, capsys):
    from pathlib import Path

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "eval_small"
    with pytest.raises(SystemExit):
        main(["report", str(fixture), "--out", str(tmp_path), "--mode", "turbo"])
    assert "unknown mode 'turbo'" in capsys.readouterr().err
    (tmp_path / "doc.md").write_text("no markers\n")
    with pytest.raises(SystemExit):
        main(["report", str(fixture), "--out", str(tmp_path / "r"), "--doc", str(tmp_path / "doc.md")])
    assert "block to fill" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_bench_takes_the_fastest_kept_schedules_across_the_sweeps(tmp_path, monkeypatch):
    from fasa.cli import bench_modes
    from fasa.eval.summary import summarize

    def write(folder, steps_of):
        modes = list(steps_of)
        lines = [
            {
                "mode": m,
                "episode": i,
                "seed": 1000 + i,
                "success": i != 0,
                "env_steps": 1,
                "steps": [steps_of[m]],
                "latency_ms": [1.0],
                "controller_us": [1.0],
                "static_steps": None,
            }
            for m in modes
            for i in range(40)
        ]
        run = {"task": "PickCube-v1", "policy": "p", "sampler": "ddim", "base_steps": 16, "episodes": 40}
        sweep = tmp_path / "results" / "knee" / folder
        sweep.mkdir(parents=True)
        (sweep / "summary.json").write_text(json.dumps(summarize(lines, {**run, "seed": 1000, "modes": modes})))
        (sweep / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))

    write("PickCube-v1-ddim-16", {"baseline": 16, "static-6": 6, "fasa-plus[min=3]": 7})
    write("PickCube-v1-ddim-16-probe", {"baseline": 16, "static-8": 8, "probe[min=4]": 5})
    monkeypatch.chdir(tmp_path)
    chosen, source = bench_modes("PickCube-v1", "ddim", 16)
    assert chosen == ("baseline", "fasa", "static-6", "probe[min=4]")
    assert "PickCube-v1-ddim-16-probe" in source


@pytest.fixture(scope="module")
def class_checkpoints(tmp_path_factory):
    """Untrained dit and flow checkpoints for PickCube-v1's shapes (no simulator needed to refuse them)."""
    import torch

    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
    from fasa.train import TrainArgs

    root = tmp_path_factory.mktemp("classes")
    folders = {}
    for name in ("dit", "flow"):
        torch.manual_seed(0)
        fields = TrainArgs(policy_class=name, dit_width=16, dit_depth=1, dit_heads=2).policy_fields()
        policy = DiffusionPolicy(DiffusionPolicyConfig(obs_dim=42, act_dim=4, **fields))
        policy.save(root / name, extra={"training": {"task": "PickCube-v1", "policy_class": name}})
        folders[name] = root / name
    return folders


def test_eval_defaults_to_the_policys_own_sampler_and_k(class_checkpoints):
    from fasa.eval.evaluate import EvalArgs

    assert (EvalArgs().sampler, EvalArgs().base_steps) == ("ddpm", 100)  # the shipped U-Net's, as before
    assert (EvalArgs(sampler="dpm").base_steps, EvalArgs(sampler="ddim").base_steps) == (16, 16)
    dit, flow = (EvalArgs(policy=class_checkpoints[name]) for name in ("dit", "flow"))
    assert (dit.sampler, dit.base_steps, flow.sampler, flow.base_steps) == ("dpm", 5, "euler", 10)
    assert EvalArgs(policy=class_checkpoints["flow"], base_steps=32).out_dir.name == "PickCube-v1-euler-32"
    assert EvalArgs(policy=class_checkpoints["dit"], sampler="ddim").base_steps == 16


@pytest.mark.parametrize(
    ("policy", "sampler", "message"),
    [
        ("flow", "ddim", "is a flow policy, which samples with euler"),
        ("flow", "dpm", "is a flow policy, which samples with euler"),
        ("dit", "euler", "is a ddpm policy, which samples with ddpm, ddim, dpm"),
        ("shipped", "euler", "is a ddpm policy, which samples with ddpm, ddim, dpm"),
    ],
)
def test_eval_refuses_a_sampler_the_policys_objective_lacks(
    class_checkpoints, policy, sampler, message, tmp_path, capsys
):
    from pathlib import Path

    folder = class_checkpoints.get(policy, Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1")
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--policy", str(folder), "--sampler", sampler, "--episodes", "1", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and f"--sampler {sampler}: " in err and message in err
    assert len(err.splitlines()) == 1 and not out.exists()


def test_eval_policy_format_lerobot_checks_the_folder_without_lerobot(tmp_path, capsys):
    from fasa.eval.evaluate import EvalArgs

    config = {"type": "diffusion", "input_features": {"observation.environment_state": {}}, "num_train_timesteps": 100}
    (tmp_path / "config.json").write_text(json.dumps(config))
    args = EvalArgs(policy=tmp_path, policy_format="lerobot", sampler="ddim", base_steps=16)
    assert args.trace is False and args.request()["policy_format"] == "lerobot"
    assert EvalArgs(policy=tmp_path, policy_format="lerobot").sampler == "ddpm"  # LeRobot's own: DDPM at 100
    assert EvalArgs(policy=tmp_path, policy_format="lerobot").base_steps == 100
    assert "policy_format" not in EvalArgs().request()  # the project's own runs keep their run.json
    with pytest.raises(SystemExit):
        main(["eval", "--policy", str(tmp_path), "--policy-format", "lerobot", "--sampler", "dpm"])
    assert "samples with ddpm, ddim" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({**config, "type": "act"}))
    with pytest.raises(SystemExit):
        main(["eval", "--policy", str(tmp_path), "--policy-format", "lerobot"])
    assert "evaluates diffusion" in capsys.readouterr().err
