"""`fasa report` from a small fixture run (2 real PickCube episodes of a tiny policy, 3 modes)."""

import dataclasses
import json
import math
from importlib import resources
from pathlib import Path

import pytest

from fasa.errors import UsageError
from fasa.eval.results import load_run
from fasa.eval.summary import summarize
from fasa.reporting.args import ReportArgs
from fasa.reporting.build import report
from fasa.reporting.pages import BEGIN, END, markers
from fasa.reporting.paper import PAPER_ROWS_FILE, load_paper_rows, paper_rows
from fasa.reporting.tables import ablation_table, main_table, paper_table, static_table, static_verdicts

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "eval_small"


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
    with pytest.raises(UsageError, match="summary.json"):
        load_run(tmp_path)
    with pytest.raises(UsageError, match="summary.json"):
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


@pytest.mark.slow
def test_report_fills_the_readme_and_doc_blocks_and_keeps_the_rest(tmp_path):
    readme = tmp_path / "README.md"
    doc = tmp_path / "docs" / "reproduction.md"
    doc.parent.mkdir()
    for document in (readme, doc):
        document.write_text(f"# title\n\nbefore\n{BEGIN}\nold numbers\n{END}\nafter\n")
    args = ReportArgs(dirs=(FIXTURE,), out=tmp_path / "results" / "report", readme=readme, doc=doc)
    report(args)
    for document in (readme, doc):
        text = document.read_text()
        assert text.startswith("# title\n\nbefore\n") and text.endswith(f"{END}\nafter\n")
        assert "old numbers" not in text
    # the README gets the headline table only, its headings nested under the README's own
    text = readme.read_text()
    assert "#### Success and speedup (ddim, K=4)" in text and "| fasa | 0.0 |" in text
    assert "static-match (N=" not in text and "Per run" not in text
    # the document gets the whole report; its image links follow the move to docs/
    text = doc.read_text()
    assert "### Success and speedup (ddim, K=4)" in text and "### Per run" in text and "static-match (N=" in text
    assert "](../results/report/success_latency_eval_small.png)" in text
    assert "](../results/report/fig3_eval_small.png)" in text
    again = readme.read_text(), doc.read_text()
    report(args)
    assert (readme.read_text(), doc.read_text()) == again  # regenerating changes nothing
    readme.write_text("no markers")
    with pytest.raises(UsageError, match="block"):
        report(ReportArgs(dirs=(FIXTURE,), out=tmp_path / "r", readme=readme))


@pytest.mark.slow
def test_a_named_block_is_filled_and_the_main_block_left_alone(tmp_path):
    readme = tmp_path / "README.md"
    begin, end = markers("metaworld")
    readme.write_text(f"{BEGIN}\nmain numbers\n{END}\n\n{begin}\nold\n{end}\n")
    report(ReportArgs(dirs=(FIXTURE,), out=tmp_path / "r", readme=readme, block="metaworld"))
    text = readme.read_text()
    assert text.startswith(f"{BEGIN}\nmain numbers\n{END}\n") and "old" not in text
    assert "#### Success and speedup (ddim, K=4)" in text.split(begin, 1)[1]
    with pytest.raises(UsageError, match="fasa report other: begin"):
        ReportArgs(dirs=(FIXTURE,), readme=readme, block="other")
    with pytest.raises(UsageError, match="--block"):
        ReportArgs(dirs=(FIXTURE,), block="a b")


@pytest.mark.slow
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


# static_verdicts on runs with successes: 30 paired episodes, an adaptive mode and its static-match schedule


def _verdict_run(target, static_mode, adaptive_wins, static_wins, adaptive_latency, static_latency, n=30):
    """A summary and its lines: episode i succeeds where i is in the mode's wins; latencies per request."""

    def episode(mode, i, success, latency, static_steps=None):
        requests = len(latency)
        return {
            "mode": mode,
            "episode": i,
            "seed": 1000 + i,
            "success": success,
            "env_steps": 10 * requests,
            "steps": [6] * requests if static_steps is None else [static_steps] * requests,
            "latency_ms": latency,
            "controller_us": [100.0] * requests,
            "s_min": [2.0] * requests,
            "s_max": [8.0] * requests,
            "motion_index": [1.0] * requests,
            "delta_vision": [None] * requests,
            "delta_force": [None] * requests,
            "force_norm": [0.0] * requests,
            "fallbacks": 0,
            "static_steps": static_steps,
            "traced": False,
        }

    lines = [episode(target, i, i in adaptive_wins, adaptive_latency) for i in range(n)]
    lines += [episode(static_mode, i, i in static_wins, static_latency, static_steps=6) for i in range(n)]
    run = {
        "task": "PickCube-v1",
        "policy": "p",
        "sampler": "ddim",
        "base_steps": 16,
        "episodes": n,
        "seed": 1000,
        "modes": [target, static_mode],
    }
    return summarize(lines, run), lines


def _by_hand(adaptive_wins, static_wins, n=30):
    """Paired difference in %: mean and mean -/+ z * sample std (ddof 1) / sqrt(n)."""
    d = [(i in adaptive_wins) - (i in static_wins) for i in range(n)]
    mean = sum(d) / n
    std = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
    half = 1.959963984540054 * std / math.sqrt(n)
    return 100 * mean, 100 * (mean - half), 100 * (mean + half)


def test_verdict_beats_when_the_adaptive_mode_wins_clearly_more_pairs():
    adaptive, static = set(range(25)), set(range(5))  # 25/30 vs 5/30, static's wins a subset of the adaptive's
    summary, lines = _verdict_run("fasa", "static-match", adaptive, static, [10.0, 30.0], [25.0])
    t, lo, hi = _by_hand(adaptive, static)
    assert (f"{t:+.1f}", f"{lo:+.1f}", f"{hi:+.1f}") == ("+66.7", "+49.5", "+83.8")
    assert static_verdicts(summary, lines) == (
        "- fasa vs static-6 (its mean budget): success 83.3 vs 16.7 %, paired difference +66.7 (+49.5, +83.8) "
        "over 30 episodes, latency fasa / static 0.80: **fasa beats the static schedule**.\n"
    )


def test_verdict_loses_when_the_static_schedule_wins_clearly_more_pairs():
    adaptive, static = set(range(5)), set(range(25))
    # three requests per adaptive episode against one: the ratio is of means per request, 20 / 16
    summary, lines = _verdict_run("fasa-plus", "static-match:fasa-plus", adaptive, static, [12.0, 18.0, 30.0], [16.0])
    t, lo, hi = _by_hand(adaptive, static)
    assert (f"{t:+.1f}", f"{lo:+.1f}", f"{hi:+.1f}") == ("-66.7", "-83.8", "-49.5")
    assert static_verdicts(summary, lines) == (
        "- fasa-plus vs static-6 (its mean budget): success 16.7 vs 83.3 %, paired difference -66.7 (-83.8, -49.5) "
        "over 30 episodes, latency fasa-plus / static 1.25: **fasa-plus loses to the static schedule**.\n"
    )


def test_verdict_does_not_beat_when_the_pairs_are_about_even():
    adaptive, static = set(range(16)), set(range(2, 17))  # 16/30 vs 15/30: +1 on episodes 0 and 1, -1 on 16
    summary, lines = _verdict_run("fasa", "static-match", adaptive, static, [10.0, 30.0], [25.0])
    t, lo, hi = _by_hand(adaptive, static)
    assert (f"{t:+.1f}", f"{lo:+.1f}", f"{hi:+.1f}") == ("+3.3", "-8.1", "+14.8")
    assert static_verdicts(summary, lines) == (
        "- fasa vs static-6 (its mean budget): success 53.3 vs 50.0 %, paired difference +3.3 (-8.1, +14.8) "
        "over 30 episodes, latency fasa / static 0.80: "
        "**fasa does not beat the static schedule (no difference this run can resolve)**.\n"
    )


def test_verdicts_pair_only_common_episodes_and_skip_static_modes_without_a_target():
    adaptive, static = set(range(25)), set(range(5))
    summary, lines = _verdict_run("fasa", "static-match", adaptive, static, [10.0, 30.0], [25.0])
    # the static schedule's last two episodes are missing: 28 pairs, the difference over those
    lines = [x for x in lines if not (x["mode"] == "static-match" and x["episode"] >= 28)]
    text = static_verdicts(summary, lines)
    t, lo, hi = _by_hand(adaptive, static, n=28)
    assert f"paired difference {t:+.1f} ({lo:+.1f}, {hi:+.1f}) over 28 episodes" in text
    assert "**fasa beats the static schedule**" in text
    # a static-match whose adaptive target is not in the summary says nothing
    without_target = dict(summary, modes={"static-match": summary["modes"]["static-match"]})
    assert static_verdicts(without_target, lines) == ""


def test_the_static_table_counts_its_ties_losses_and_wins():
    won = _verdict_run("fasa", "static-match", set(range(25)), set(range(5)), [10.0], [25.0])
    lost = _verdict_run("fasa-plus", "static-match:fasa-plus", set(range(5)), set(range(25)), [10.0], [25.0])
    even = _verdict_run("fasa", "static-match", set(range(16)), set(range(2, 17)), [10.0], [25.0])
    table = static_table([won, lost, even, even], ["a", "b", "c", "d"])
    assert [row.split(" | ")[-2] for row in table.splitlines()[2:6]] == [
        "beats",
        "loses",
        "no resolvable difference",
        "no resolvable difference",
    ]
    assert table.endswith(
        "4 comparisons: the adaptive mode ties in 2 (no resolvable difference), loses in 1 and wins in 1 "
        "(each at 95 %; chance alone flags about one in twenty).\n"
    )
    assert static_table([lost], ["b"]).endswith(
        "1 comparison: the adaptive mode ties in 0 (no resolvable difference), loses in 1 and wins in 0 "
        "(each at 95 %; chance alone flags about one in twenty).\n"
    )


def _knee_run(tmp_path):
    """40 paired episodes: static-2 fails often, static-4 and the adaptive mode keep the baseline's success."""
    from fasa.eval.summary import summarize

    def line(mode, episode, success, steps):
        n = len(steps)
        return {
            "mode": mode,
            "episode": episode,
            "seed": 1000 + episode,
            "success": success,
            "env_steps": 10,
            "steps": steps,
            "latency_ms": [float(s) for s in steps],
            "controller_us": [1.0] * n,
            "encode_ms": [0.1] * n,
            "static_steps": None,
        }

    lines = []
    for i in range(40):
        good = i % 4 != 0  # 30 of 40
        lines.append(line("baseline", i, good, [16, 16]))
        lines.append(line("static-2", i, good and i % 2 == 0, [2, 2]))
        lines.append(line("static-4", i, good, [4, 4]))
        lines.append(line("fasa-plus[min=3]", i, good, [4, 5]))
    for x in lines:
        if x["mode"].startswith("static-"):
            x["static_steps"] = int(x["mode"].removeprefix("static-"))
    run = {
        "task": "PickCube-v1",
        "policy": "p",
        "sampler": "ddim",
        "base_steps": 16,
        "episodes": 40,
        "seed": 1000,
        "modes": ["baseline", "static-2", "static-4", "fasa-plus[min=3]"],
    }
    return summarize(lines, run), lines


def test_the_knee_table_names_the_fastest_schedules_that_keep_success(tmp_path):
    from fasa.reporting.knee import fastest_kept
    from fasa.reporting.plots import plot_knee
    from fasa.reporting.tables import knee_headline, knee_table

    summary, lines = _knee_run(tmp_path)
    assert fastest_kept(summary) == {"static": "static-4", "adaptive": "fasa-plus[min=3]"}
    table = knee_table(summary, lines, "knee")
    assert "| static | static-4 | 4.0 | 75.0 | +0.0 (+0.0, +0.0) | 4.00x |" in table
    # the adaptive mode (4.5 steps) against the static schedule just below its budget (static-4), paired
    assert (
        "| fasa-plus[min=3] | 4.50 | 75.0 | static-4 | 75.0 | +0.0 (+0.0, +0.0) | no resolvable difference |" in table
    )
    from fasa.reporting.knee import static_curve_at

    s2, s4 = (summary["modes"][m]["success_rate"] for m in ("static-2", "static-4"))
    assert static_curve_at(summary, ["static-2", "static-4"], 3.0) == pytest.approx((s2 + s4) / 2)
    assert static_curve_at(summary, ["static-2", "static-4"], 1.0) is None  # below the curve: no reference
    headline = knee_headline([(summary, lines)], ["knee"])
    assert "static-4: 4.0 steps" in headline and "fasa-plus[min=3]: 4.5 steps" in headline
    png = plot_knee(summary, tmp_path / "knee.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a schedule that never succeeds has an interval starting at 0 % (rounding may put it a hair above)
    summary["modes"]["static-2"].update(success_rate=0.0, success_ci95=[1e-17, 0.0874])
    plot_knee(summary, tmp_path / "zero.png")


def test_each_adaptive_mode_also_meets_the_static_schedule_just_above_its_budget(tmp_path):
    from fasa.eval.summary import summarize
    from fasa.reporting.tables import knee_table

    summary, lines = _knee_run(tmp_path)
    # no static above fasa-plus[min=3]'s 4.5 steps yet: the columns say so
    row = next(r for r in knee_table(summary, lines).splitlines() if r.startswith("| fasa-plus[min=3] |"))
    assert row.endswith("| - | - | - | - |")
    extra = []
    for x in (x for x in lines if x["mode"] == "baseline"):
        i = x["episode"]
        success = x["success"] and i % 5 != 0  # fails 6 of the adaptive mode's 30 successes
        extra.append({**x, "mode": "static-6", "success": success, "steps": [6, 6], "static_steps": 6})
    run = {**{k: summary[k] for k in ("task", "policy", "sampler", "base_steps", "episodes", "seed")}}
    run["modes"] = [*summary["modes"], "static-6"]
    summary = summarize(lines + extra, run)
    row = next(r for r in knee_table(summary, lines + extra).splitlines() if r.startswith("| fasa-plus[min=3] |"))
    # paired against static-6, which spends more: +15 points (6 of 40 episodes)
    assert "| static-6 | 60.0 | +15.0 (" in row and row.endswith("| beats it |")


def test_no_schedule_that_keeps_success_is_said(tmp_path):
    from fasa.reporting.knee import fastest_kept
    from fasa.reporting.tables import knee_table

    summary, lines = _knee_run(tmp_path)
    for x in lines:
        if x["mode"] in ("static-4", "fasa-plus[min=3]"):
            x["success"] = x["success"] and x["episode"] % 2 == 0
    from fasa.eval.summary import summarize

    summary = summarize(
        lines,
        {
            **{k: summary[k] for k in ("task", "policy", "sampler", "base_steps", "episodes", "seed")},
            "modes": list(summary["modes"]),
        },
    )
    assert fastest_kept(summary) == {"static": None, "adaptive": None}
    assert "| static | none |" in knee_table(summary, lines) and "| adaptive | none |" in knee_table(summary, lines)


def test_runs_of_the_same_folder_name_keep_their_plots_apart():
    from fasa.reporting.labels import run_names

    folders = [Path("results/eval/PickCube-v1-ddim-16"), Path("results/knee/PickCube-v1-ddim-16"), Path("r/Push")]
    assert run_names(folders) == ["eval-PickCube-v1-ddim-16", "knee-PickCube-v1-ddim-16", "Push"]


def test_paper_table_sets_the_project_runs_of_a_sampler_beneath_the_paper_row():
    summary, lines = load_run(FIXTURE)
    assert paper_table([(summary, lines)], ["eval_small"], "dpm") == ""  # a ddim run has no paper row
    as_dpm = {**summary, "sampler": "dpm"}
    table = paper_table([(as_dpm, lines)], ["eval_small"], "dpm")
    rows = [line for line in table.splitlines() if line.startswith("| ")][1:]
    assert rows[0].startswith("| RDT, paper Table 2 |") and "| 86.11 | 87.50 |" in rows[0]
    fasa, base = summary["modes"]["fasa"], summary["modes"]["baseline"]
    assert len(rows) == 2 and "`eval_small`" in rows[1]
    assert f"| {100 * base['success_rate']:.1f} (" in rows[1] and f"| {fasa['mean_steps']:.2f} |" in rows[1]
    assert f"static-{summary['modes']['static-match']['static_steps']}: " in rows[1]
    # the flow row is Table 3's, force-free: a run without that mode is left out
    assert paper_table([({**summary, "sampler": "euler"}, lines)], ["eval_small"], "euler") == ""


def test_the_shipped_paper_rows_load_from_the_data_file():
    rows = load_paper_rows()
    assert list(rows) == ["dpm", "euler"] and paper_rows() == rows  # the file's order: the report's sections
    assert (rows["dpm"].label, rows["dpm"].baseline_steps, rows["dpm"].speedup) == ("RDT, paper Table 2", 5, 1.23)
    assert (rows["euler"].mode, rows["euler"].fasa_steps, rows["euler"].speedup) == ("fasa-force-free", 19.79, None)


def _rows_file(tmp_path, **changes):
    data = json.loads(resources.files("fasa.reporting").joinpath(PAPER_ROWS_FILE).read_text())  # the shipped one
    row = {**data["rows"]["dpm"], **changes}
    data["rows"]["dpm"] = {k: v for k, v in row.items() if v != "DROP"}
    path = tmp_path / "rows.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"speedup": "DROP"}, "row 'dpm': missing fields ['speedup'], unknown fields []"),
        ({"speed_up": 1.2}, "unknown fields ['speed_up']"),
        ({"baseline_steps": 5.5}, "row 'dpm': baseline_steps must be an integer >= 1, got 5.5"),
        ({"fasa_success": 187.5}, "row 'dpm': fasa_success must be a success % in [0, 100], got 187.5"),
        ({"fasa_steps": -1}, "row 'dpm': fasa_steps must be a number > 0 or null, got -1"),
        ({"label": ""}, "row 'dpm': label must be a non-empty string"),
        ({"mode": "turbo"}, "row 'dpm': mode: unknown mode 'turbo'"),
    ],
)
def test_a_malformed_paper_row_is_a_one_line_error_naming_the_file_row_and_field(tmp_path, changes, message):
    path = _rows_file(tmp_path, **changes)
    with pytest.raises(UsageError) as error:
        load_paper_rows(path)
    text = str(error.value)
    assert text.startswith(f"{path}: ") and message in text and len(text.splitlines()) == 1


def test_a_paper_rows_file_that_is_not_json_or_has_no_rows_is_a_one_line_error(tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text('{"rows": {"dpm": ')
    with pytest.raises(UsageError, match=r"broken.json: not JSON \(.*line 1 column"):
        load_paper_rows(broken)
    empty = tmp_path / "empty.json"
    empty.write_text('{"rows": {}}')
    with pytest.raises(UsageError, match="empty.json: needs a non-empty object 'rows'"):
        load_paper_rows(empty)
    with pytest.raises(UsageError, match="missing.json: file not found"):
        load_paper_rows(tmp_path / "missing.json")


def test_paper_table_takes_other_rows():
    summary, lines = load_run(FIXTURE)
    mine = {"ddim": dataclasses.replace(paper_rows()["dpm"], label="a row of my own")}
    table = paper_table([(summary, lines)], ["eval_small"], "ddim", mine)
    assert "| a row of my own |" in table and "`eval_small`" in table
