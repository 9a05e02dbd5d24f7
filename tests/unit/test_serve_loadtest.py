"""`fasa loadtest --serve`: one configuration's server started, driven, stopped, resumed; the experiment files
that sweep it plan what the committed sweeps hold (legacy/results/serve and legacy/results/engines/serve: both
measured the first-recipe PickCube U-Net, now legacy/checkpoints/PickCube-v1)."""

import json
import re
import sys
from pathlib import Path

import pytest

pytest.importorskip("websockets")
pytest.importorskip("torch")

from fasa.errors import UsageError  # noqa: E402
from fasa.eval.sweep import load_experiment, plan  # noqa: E402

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

    from fasa.serve.commands import LoadtestArgs

    args = tyro.cli(LoadtestArgs, args=["--url", "ws://127.0.0.1:8765", "--clients", "4", "--out", "r.json"])
    assert args.clients == (4,) and args.out == Path("r.json") and not args.serve and args.serve_argv()[:1] == []


def loadtest_runs(name: str, **overrides) -> list:
    runs = plan(load_experiment(ROOT / "experiments" / name), overrides)
    assert all(r.python == sys.executable and not r.skipped for r in runs)
    return runs


def option(argv: tuple[str, ...], flag: str) -> list[str]:
    start = argv.index(flag) + 1
    end = next((i for i in range(start, len(argv)) if argv[i].startswith("--")), len(argv))
    return list(argv[start:end])


RETIRED_POLICY = {"policy": "legacy/checkpoints/PickCube-v1"}
"""The weights the committed sweeps served (checkpoints/PickCube-v1 when they ran), where they are now."""


@pytest.mark.parametrize(
    ("name", "root", "overrides"),
    [
        # how the committed sweep was measured (15 s per point after a 2 s warm-up)
        ("loadtest.toml", "legacy/results/serve", {"duration": 15, "warmup": 2}),
        ("engines-loadtest.toml", "legacy/results/engines/serve", {}),
    ],
)
def test_each_experiment_plans_exactly_the_committed_sweep(name, root, overrides):
    """Every committed configuration folder is one planned server, every clients-N.json one of its counts
    under the same options (so the sweep, run again on the weights it served, skips them all), and the last step
    is the summary."""
    overrides = overrides | RETIRED_POLICY | {"out": root}
    runs = loadtest_runs(name, **overrides)
    *serves, summary = runs
    assert summary.argv == ("loadtest", "--summarize", root, "--budget-ms", "200")
    committed = {p.parent.name for p in (ROOT / root).glob("*/clients-*.json")}
    assert {Path(option(r.argv, "--out")[0]).name for r in serves} == committed
    for run in serves:
        assert "--serve" in run.argv and option(run.argv, "--policy") == [RETIRED_POLICY["policy"]]
        assert option(run.argv, "--sampler") == ["ddim"] and option(run.argv, "--base-steps") == ["16"]
        folder = ROOT / option(run.argv, "--out")[0]
        label = option(run.argv, "--label")[0]
        assert label == folder.name
        reports = [json.loads(p.read_text()) for p in folder.glob("clients-*.json")]
        assert sorted(r["clients"] for r in reports) == sorted(int(n) for n in option(run.argv, "--clients"))
        for report in reports:
            assert report["label"] == label
            assert report["duration_s"] == float(option(run.argv, "--duration")[0])
            assert report["warmup_s"] == float(option(run.argv, "--warmup")[0])
            assert report["rate_hz_per_robot"] == float(option(run.argv, "--rate")[0])
        mode, batch, engine = (option(run.argv, flag)[0] for flag in ("--mode", "--max-batch", "--engine"))
        assert label == f"{mode}-batch{batch}" + ("" if engine == "traced" else f"-{engine}")


def test_the_summaries_the_experiments_end_in_are_the_committed_ones(tmp_path):
    """The summary step recomputes each committed summary.json from its reports (copied: results stay as they are)."""
    import shutil

    from fasa.serve.loadtest.summary import summarize_results

    for root in ("legacy/results/serve", "legacy/results/engines/serve"):
        copy = tmp_path / root
        for path in (ROOT / root).glob("*/clients-*.json"):
            (copy / path.parent.name).mkdir(parents=True, exist_ok=True)
            shutil.copy(path, copy / path.parent.name / path.name)
        summary = summarize_results(copy, 200.0)
        assert json.loads(json.dumps(summary)) == json.loads((ROOT / root / "summary.json").read_text())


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
