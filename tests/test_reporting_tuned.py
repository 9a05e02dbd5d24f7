"""The table of committed tune runs against their sweeps (fasa.reporting.tuned), on the committed files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fasa.reporting.tuned import BLOCK, brief, measure, table
from fasa.tuning.replay import sweep_answer

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def result(request):
    import os

    here = os.getcwd()
    os.chdir(ROOT)  # the committed folders are named relative to the checkout
    try:
        return measure()
    finally:
        os.chdir(here)


def test_every_committed_tune_run_has_a_row_naming_its_schedule_and_evidence(result):
    folders = sorted(p.parent.name for p in (ROOT / "results/tune").glob("*/schedule.json"))
    assert sorted(Path(r["folder"]).name for r in result["rows"]) == folders
    for r in result["rows"]:
        schedule = json.loads((ROOT / r["folder"] / "schedule.json").read_text())
        assert r["answer"] == schedule["mode"] and r["episodes"] == schedule["evidence"]["episodes_spent"]
        assert r["lower_bound"] >= -0.05 or r["answer"] == "baseline"  # kept: the bound clears the margin


def test_the_sweep_answer_is_its_fastest_static_whose_fixed_n_interval_clears_the_margin(result):
    pick = next(r for r in result["rows"] if r["folder"].endswith("PickCube-v1-ddim-16"))
    summary = json.loads((ROOT / pick["sweep"] / "summary.json").read_text())
    kept = [
        m
        for m, v in summary["modes"].items()
        if m.startswith("static-") and v["success_diff_vs_baseline"]["ci95"][0] >= -0.05
    ]
    assert pick["sweep_answer"] == sweep_answer(summary) == min(kept, key=lambda m: int(m[7:]))
    assert pick["agreement"] == ("same" if pick["answer"] == pick["sweep_answer"] else "slower (safer)")
    lines = (ROOT / pick["sweep"] / "episodes.jsonl").read_text().splitlines()
    assert pick["sweep_episodes"] == len(lines) and pick["episodes_ratio"] == pick["episodes"] / len(lines)


def test_the_table_has_a_line_per_run_and_states_the_target(result):
    text = table(result)
    assert sum(line.startswith("| ") for line in text.splitlines()) == 1 + len(result["rows"])
    assert "target at most 0.33" in text


def test_the_readme_block_is_the_brief_table_of_the_committed_runs(result):
    """The README quotes exactly what the committed schedules say (regenerated, not hand-copied)."""
    from fasa.reporting.pages import markers

    begin, end = markers(BLOCK)
    readme = (ROOT / "README.md").read_text()
    assert readme.split(begin)[1].split(end)[0].strip() == brief(result).strip()


def test_every_row_names_the_engine_its_run_json_records_under_either_name(result):
    named = []
    for r in result["rows"]:
        run = json.loads((ROOT / r["folder"] / "run.json").read_text())
        assert r["engine"] == run.get("engine", run.get("unet"))
        named.append(r["engine"])
    assert all(named)  # every committed tune run names its engine (the older ones as "unet")
