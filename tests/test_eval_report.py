"""`fasa report` from a small fixture run (2 real PickCube episodes of a tiny policy, 3 modes)."""

import json
from pathlib import Path

import pytest

from fasa.bench.report import BEGIN, END, ReportArgs, ablation_table, load_run, main_table, report, static_verdicts

FIXTURE = Path(__file__).parent / "fixtures" / "eval_small"


def test_tables_carry_the_summary_numbers():
    summary, lines = load_run(FIXTURE)
    table = main_table([summary])
    assert "PickCube-v1" in table and "baseline (ddim, K=4)" in table
    fasa_row = next(line for line in table.splitlines() if line.startswith("| fasa"))
    assert f"{summary['modes']['fasa']['speedup']:.2f}x" in fasa_row
    ablation = ablation_table(summary)
    assert "static-match (N=4)" in ablation
    assert len([line for line in ablation.splitlines() if line.startswith("| ")]) == 1 + len(summary["modes"])


def test_report_writes_markdown_and_plots(tmp_path):
    path = report(ReportArgs(dirs=(FIXTURE,), out=tmp_path))
    text = path.read_text()
    assert "# FASA evaluation report" in text
    for png in ("fig3_eval_small.png", "success_latency_eval_small.png"):
        assert f"({png})" in text
        data = (tmp_path / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_missing_summary_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="summary.json"):
        load_run(tmp_path)
    with pytest.raises(FileNotFoundError, match="summary.json"):
        report(ReportArgs(dirs=(tmp_path,), out=tmp_path / "r"))


def test_unfinished_runs_are_listed_not_reported(tmp_path):
    running = tmp_path / "running"
    running.mkdir()
    (running / "episodes.jsonl").write_text('{"mode": "baseline"}\n' * 3)
    text = report(ReportArgs(dirs=(FIXTURE, running), out=tmp_path / "r")).read_text()
    assert f"`{running}` (3 episode lines)" in text and "static-match (N=" in text


def test_static_verdict_compares_fasa_with_its_equal_budget_schedule():
    summary, lines = load_run(FIXTURE)
    text = static_verdicts(summary, lines)
    n = summary["modes"]["static-match"]["static_steps"]
    assert text.startswith(f"- fasa vs static-{n} (its mean budget)") and "over 2 episodes" in text
    fasa = [x["success"] for x in lines if x["mode"] == "fasa"]
    static = [x["success"] for x in lines if x["mode"] == "static-match"]
    if fasa == static:  # no paired difference at all: the verdict must not claim a winner
        assert "does not beat the static schedule" in text


def test_report_fills_the_readme_block_and_keeps_the_rest(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{BEGIN}\nold numbers\n{END}\nafter\n")
    report(ReportArgs(dirs=(FIXTURE,), out=tmp_path / "results" / "report", readme=readme))
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n") and text.endswith(f"{END}\nafter\n")
    assert "old numbers" not in text and "static-match (N=" in text
    assert "](results/report/success_latency_eval_small.png)" in text
    again = readme.read_text()
    report(ReportArgs(dirs=(FIXTURE,), out=tmp_path / "results" / "report", readme=readme))
    assert readme.read_text() == again  # regenerating changes nothing
    readme.write_text("no markers")
    with pytest.raises(ValueError, match="block"):
        report(ReportArgs(dirs=(FIXTURE,), out=tmp_path / "r", readme=readme))


def test_two_runs_of_one_task_and_sampler_keep_their_plots_apart(tmp_path):
    # a second run of the same task, sampler and K (as the force-free run is), without a `fasa` mode
    variant = tmp_path / "eval_small-force-free"
    summary, lines = load_run(FIXTURE)
    summary["modes"] = {k: v for k, v in summary["modes"].items() if k != "fasa"} | {
        "fasa-force-free": summary["modes"]["fasa"]
    }
    variant.mkdir()
    (variant / "summary.json").write_text(json.dumps(summary))
    renamed = [dict(x, mode="fasa-force-free") if x["mode"] == "fasa" else x for x in lines]
    (variant / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in renamed))
    text = report(ReportArgs(dirs=(FIXTURE, variant), out=tmp_path / "r")).read_text()
    for stem in ("eval_small", "eval_small-force-free"):
        assert f"(success_latency_{stem}.png)" in text and (tmp_path / "r" / f"success_latency_{stem}.png").exists()
    # its episode trace shows its own adaptive mode
    assert "(fig3_eval_small-force-free.png)" in text and "(`eval_small-force-free`)" in text
