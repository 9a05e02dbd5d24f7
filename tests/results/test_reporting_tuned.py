"""The table of committed tune runs against their sweeps (lab.tuned), on the committed files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lab.replay import sweep_answer
from lab.tuned import BLOCK, brief, measure, table

ROOT = Path(__file__).resolve().parents[2]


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
    folders = sorted(
        str(p.parent.relative_to(ROOT))
        for root in ("results/tune", "legacy/results/tune")
        for p in (ROOT / root).glob("*/schedule.json")
    )
    assert sorted(r["folder"] for r in result["rows"]) == folders
    for r in result["rows"]:
        schedule = json.loads((ROOT / r["folder"] / "schedule.json").read_text())
        assert r["answer"] == schedule["mode"] and r["episodes"] == schedule["evidence"]["episodes_spent"]
        assert r["lower_bound"] >= -0.05 or r["answer"] == "baseline"  # kept: the bound clears the margin


def test_the_sweep_answer_is_its_fastest_static_whose_fixed_n_interval_clears_the_margin(result):
    pick = next(r for r in result["rows"] if r["folder"] == "legacy/results/tune/PickCube-v1-ddim-16")
    assert pick["sweep"] == "legacy/results/knee/PickCube-v1-ddim-16"  # the first-recipe policy's own sweep
    summary = json.loads((ROOT / pick["sweep"] / "summary.json").read_text())
    kept = [
        m
        for m, v in summary["modes"].items()
        if m.startswith("static-") and v["success_diff_vs_baseline"]["ci95"][0] >= -0.05
    ]
    assert pick["sweep_answer"] == sweep_answer(summary) == min(kept, key=lambda m: int(m[7:]))
    assert pick["agreement"] == ("same" if pick["answer"] == pick["sweep_answer"] else "slower (safer)")
    lines = [json.loads(x) for x in (ROOT / pick["sweep"] / "episodes.jsonl").read_text().splitlines()]
    # the sweep's cost: its episodes in the modes tune's candidates cover (the baseline and its static N < 16)
    covered = [
        x for x in lines if x["mode"] == "baseline" or (x["mode"].startswith("static-") and int(x["mode"][7:]) < 16)
    ]
    assert pick["sweep_episodes"] == len(covered) < pick["sweep_episodes_all_modes"] == len(lines)
    assert pick["episodes_ratio"] == pick["episodes"] / len(covered)


def test_a_replaced_policys_tune_is_held_against_its_own_sweeps_only(result):
    """legacy/ holds the first-recipe PickCube and PushCube U-Nets' runs; the retrained weights at the same checkpoint
    path have sweeps of their own, which a legacy tune run must not be held against (nor the other way round)."""
    for r in result["rows"]:
        assert all(Path(s).parts[0] == "legacy" for s in r["sweeps"]) == r["legacy"] or not r["sweeps"]
        assert r["procedure_version"] in (1, 2)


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
    assert "legacy" not in brief(result)  # what a user deploys: the shipped policies' schedules


def test_every_row_names_the_engine_its_run_json_records_under_either_name(result):
    named = []
    for r in result["rows"]:
        run = json.loads((ROOT / r["folder"] / "run.json").read_text())
        assert r["engine"] == run.get("engine", run.get("unet"))
        named.append(r["engine"])
    assert all(named)  # every committed tune run names its engine (the older ones as "unet")


def test_the_ratio_is_also_given_per_sweep_length_and_the_groups_cover_every_compared_run(result):
    """A 50-pair sweep cannot confirm a 5-point margin, so the ratio against it is reported apart from the rest."""
    groups = result["by_sweep_pairs"]
    compared = [r for r in result["rows"] if r.get("sweep_pairs")]
    assert sorted(groups, key=int) == sorted({str(r["sweep_pairs"]) for r in compared}, key=int)
    for n, mean in groups.items():
        ratios = [r["episodes_ratio"] for r in compared if r["sweep_pairs"] == int(n)]
        assert mean == pytest.approx(sum(ratios) / len(ratios))
    assert "pairs per mode" in table(result)
