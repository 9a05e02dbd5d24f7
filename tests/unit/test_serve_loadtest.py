"""`fasa loadtest --serve`: one configuration's server started, driven, stopped, resumed (the experiment files
that sweep it are checked against the committed sweeps in tests/results/test_loadtest_sweeps.py)."""

import json
import re
import sys
from pathlib import Path

import pytest

pytest.importorskip("websockets")
pytest.importorskip("torch")

from fasa.errors import UsageError  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
RECORDING = ROOT / "results" / "serve" / "episodes" / "PickCube-v1.npz"


def fasa(argv: list[str], capsys) -> tuple[int, str, str]:
    """``fasa ARGV`` in this process (the server it starts is a real child process); exit code, stdout, stderr."""
    from fasa.cli import main

    try:
        main(argv)
        code = 0
    except SystemExit as stop:
        code = stop.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.slow
def test_serve_runs_the_shipped_policy_writes_each_count_and_resumes(tmp_path, capsys):
    out = tmp_path / "static-2-batch32"
    argv = ["loadtest", "--serve", "--policy", str(POLICY), "--sampler", "ddim", "--base-steps", "16",
            "--mode", "static-2", "--max-batch", "32", "--threads", "1", "--clients", "1", "--duration", "2",
            "--warmup", "0.5", "--rate", "2.5", "--episodes", str(RECORDING), "--label", "static-2-batch32",
            "--out", str(out)]  # fmt: skip
    code, printed, err = fasa(argv, capsys)
    assert code == 0, err
    report = json.loads((out / "clients-1.json").read_text())
    assert report["label"] == "static-2-batch32" and report["clients"] == 1
    assert report["requests"] > 0 and report["errors"] == 0
    assert report["steps_per_request"]["histogram"] == {"2": report["requests"]}  # static-2: the server's mode
    assert report["served_by"].startswith(f"fasa serve --policy {POLICY} --sampler ddim --base-steps 16")
    assert re.fullmatch(r"ws://127\.0\.0\.1:\d+", report["url"]) and not report["url"].endswith(":0")
    assert not (out / "serve.log").exists()  # kept only where the server failed
    assert "1 robots, " in printed

    # a second call finds the count written and starts no server
    written = (out / "clients-1.json").read_bytes()
    code, printed, err = fasa(argv, capsys)
    assert code == 0, err
    assert "clients-1.json is there, 1 robots skipped" in printed and "starting fasa serve" not in printed
    assert (out / "clients-1.json").read_bytes() == written

    # the summary of the folder above, as the experiment's last step writes it
    code, printed, err = fasa(["loadtest", "--summarize", str(tmp_path), "--budget-ms", "200"], capsys)
    assert code == 0, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    row = summary["configurations"]["static-2-batch32"]["clients"]["1"]
    assert row["requests_per_s"] == report["requests_per_s"] and row["latency_ms"] == report["latency_ms"]
    assert "| static-2-batch32 | 2.0 |" in printed


@pytest.mark.slow
def test_a_server_that_cannot_start_is_one_line_ending_in_its_log(tmp_path, capsys):
    out = tmp_path / "missing"
    code, _, err = fasa(["loadtest", "--serve", "--policy", str(tmp_path / "no-such-policy"), "--clients", "1",
                         "--duration", "2", "--episodes", str(RECORDING), "--out", str(out)], capsys)  # fmt: skip
    assert code == 2
    line = err.strip()
    assert len(line.splitlines()) == 1
    assert line.startswith("fasa: error: fasa serve exited 2 before it was ready")
    assert f"{out / 'serve.log'}: " in line and "no policy checkpoint" in line  # the server's own last line
    assert (out / "serve.log").is_file() and not (out / "clients-1.json").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--serve"], "--serve needs --policy"),
        (["--policy", str(POLICY)], "--policy is an option of the server: only with --serve"),
        (["--serve", "--policy", str(POLICY), "--url", "ws://127.0.0.1:1"], "not with --url"),
        (["--serve", "--policy", str(POLICY), "--mode", "turbo"], "unknown mode 'turbo'"),
        (["--serve", "--policy", str(POLICY), "--engine", "tensorrt"], "--engine must be one of"),
        (["--clients", "1", "2", "--out", "report.json"], "holds one report: give a folder"),
        (["--clients", "2", "2"], "names a count twice"),
        (["--clients", "1", "0"], "need --clients >= 1"),
        (["--summarize", "results/serve", "--serve"], "--summarize ROOT runs nothing"),
    ],
)
def test_options_that_disagree_are_one_line_before_anything_starts(argv, message, capsys):
    code, printed, err = fasa(["loadtest", *argv], capsys)
    assert code == 2 and "starting fasa serve" not in printed
    assert err.strip().startswith("fasa: error: ") and message in err and len(err.strip().splitlines()) == 1


def test_a_plain_url_and_one_report_file_still_parse_as_before():
    import tyro

    from fasa.serve.loadtest_command import LoadtestArgs

    args = tyro.cli(LoadtestArgs, args=["--url", "ws://127.0.0.1:8765", "--clients", "4", "--out", "r.json"])
    assert args.clients == (4,) and args.out == Path("r.json") and not args.serve and args.serve_argv()[:1] == []


def children() -> set[int]:
    """This process's child processes, zombies included (Linux /proc)."""
    import os

    found = set()
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
        except OSError:  # gone meanwhile
            continue
        if int(fields.get("PPid", "0").strip()) == os.getpid():
            found.add(int(status.parent.name))
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_server_not_ready_in_time_is_stopped_and_named_with_its_log(tmp_path):
    from fasa.serve.loadtest.launch import start_server

    before = children()
    with pytest.raises(UsageError, match=r"^fasa serve was not ready after 0\.5 s \(.*serve\.log: "):
        start_server(["--policy", str(POLICY), "--sampler", "ddim", "--base-steps", "16"], tmp_path / "serve.log",
                     timeout=0.5)  # fmt: skip
    assert children() == before  # stopped and reaped, not left loading the policy
