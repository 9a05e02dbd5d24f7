"""`fasa`'s subcommand names, checked before tyro parses (through a real subprocess, as a user runs it), and
`fasa timing-costs`, the measurement scripts as subcommands."""

import json
import subprocess
import sys

import pytest

from fasa.bench.costs import SUBCOMMANDS
from fasa.cli import main


def _fasa(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fasa", *argv], capture_output=True, text=True, timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("argv", [["nosuch"], ["nosuch", "--help"], ["nosuch", "-h"], ["--help", "nosuch"]])
def test_an_unknown_subcommand_exits_2_with_one_line_even_before_help(argv):
    result = _fasa(*argv)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.startswith("fasa: error: unknown subcommand 'nosuch'; the subcommands are bench, ")
    assert len(result.stderr.strip().splitlines()) == 1 and "timing-costs" in result.stderr


@pytest.mark.slow
def test_no_subcommand_is_one_line_and_the_help_still_works():
    result = _fasa()
    assert result.returncode == 2 and result.stderr.startswith("fasa: error: a subcommand is needed: one of bench")
    assert len(result.stderr.strip().splitlines()) == 1
    for argv in (["--help"], ["report", "--help"], ["timing-costs", "reset", "--help"]):
        result = _fasa(*argv)
        assert result.returncode == 0 and result.stdout.startswith("usage: fasa"), (argv, result.stderr)
    assert "{bench,calibrate," in _fasa("--help").stdout
    assert "{train-speed,render,reset,denoiser-latency,ray-scaling}" in _fasa("timing-costs", "--help").stdout
    # the names the CLI checks before tyro are the ones tyro offers
    assert "{" + ",".join(SUBCOMMANDS) + "}" in _fasa("timing-costs", "--help").stdout


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["timing-costs", "nosuch"], "fasa timing-costs: unknown subcommand 'nosuch'; its subcommands are train"),
        (["timing-costs", "nosuch", "--help"], "fasa timing-costs: unknown subcommand 'nosuch'"),
        (["timing-costs", "-h", "nosuch"], "fasa timing-costs: unknown subcommand 'nosuch'"),
        (["timing-costs"], "fasa timing-costs needs one of train-speed, render, reset, denoiser-latency, ray-scaling"),
    ],
)
def test_an_unknown_measurement_of_timing_costs_is_one_line_even_before_help(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith(f"fasa: error: {message}")
    assert len(captured.err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["timing-costs", "reset", "--repeats", "0"], "--repeats must be >= 1, got 0"),
        (["timing-costs", "render", "--steps", "0", "--image-size", "0"], "--image-size, --steps must be >= 1, got 0"),
        (["timing-costs", "render", "--task", "Foo-v1"], "unknown task 'Foo-v1'"),
        (["timing-costs", "train-speed", "--rounds", "0"], "--rounds must be >= 1, got 0"),
        (["timing-costs", "train-speed", "--demos", "/nonexistent/demos"], "no finished demonstrations"),
    ],
)
def test_timing_costs_user_errors_are_one_line_and_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: ") and message in err and len(err.splitlines()) == 1


@pytest.mark.sim
def test_reset_cost_times_a_rebuilt_scene_against_a_plain_reset(maniskill, tmp_path):
    out = tmp_path / "reset.json"
    result = _fasa("timing-costs", "reset", "--repeats", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    written = json.loads(out.read_text())
    assert written == json.loads(result.stdout) and written["repeats"] == 2
    # rebuilding the scene loads assets again: it costs more than a plain reset, whatever the machine
    assert written["reconfigure_reset_s"] > written["plain_reset_s"] > 0
    assert written["ratio"] == pytest.approx(written["reconfigure_reset_s"] / written["plain_reset_s"])
    assert written["command"] == "fasa timing-costs reset --task PickCube-v1 --repeats 2"


@pytest.mark.sim
def test_the_old_render_script_forwards_to_timing_costs(maniskill, tmp_path):
    out = tmp_path / "render.json"
    result = subprocess.run(
        [sys.executable, "scripts/render_cost.py", "--steps", "2", "--image-size", "32", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    written = json.loads(out.read_text())
    assert (written["steps"], written["image_size"]) == (2, 32)
    # a rendered frame costs more than none
    assert written["rgb_step_ms"] > written["state_step_ms"] > 0
    assert written["command"] == "fasa timing-costs render --task PickCube-v1 --image-size 32 --steps 2"
