"""The search of `fasa tune` replayed on committed sweeps and tune runs (lab.replay), and the tables of
results/tune/README.md that report it with the simulated problems (lab.tune_checks): on the committed
files, no simulator."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from fasa.reporting.pages import markers
from fasa.tuning.sequential import ALPHA, alpha_split
from lab.replay import covered_episodes, replay, replay_tune_run, tune_adaptive
from lab.tune_checks import (
    REPLAY_BLOCK,
    SIMULATION_BLOCK,
    VALIDATION_BLOCK,
    _case,
    replay_table,
    simulation_table,
    validation_table,
)

ROOT = Path(__file__).resolve().parents[2]
LEGACY_PICK = Path("legacy/results/knee/PickCube-v1-ddim-16")
"""The first-recipe PickCube U-Net's knee sweep: statics 1-6 and 8, 300 pairs, beside four adaptive modes."""


@pytest.fixture(autouse=True)
def in_checkout():
    here = os.getcwd()
    os.chdir(ROOT)  # the committed folders are named relative to the checkout
    yield
    os.chdir(here)


def test_a_sweeps_cost_is_its_episodes_in_the_modes_tune_covers():
    cost = covered_episodes(LEGACY_PICK)
    assert cost["covered_modes"] == ["baseline", *(f"static-{n}" for n in (1, 2, 3, 4, 5, 6, 8))]
    assert (cost["covered"], cost["all_modes"]) == (8 * 300, 12 * 300)  # fasa-plus and its variants are not tune's


def test_a_replayed_sweep_prices_each_n_at_tunes_share_and_spends_less_than_it():
    run = json.loads((LEGACY_PICK / "run.json").read_text())
    assert tune_adaptive(run) == ("fasa-plus-probe[min=4]",)
    row = replay(LEGACY_PICK)
    shares = alpha_split(list(range(1, 16)), ["fasa-plus-probe[min=4]"], 16)
    for name, c in row["tune_candidates"].items():
        assert math.isclose(c["alpha"], shares[name])
    assert row["tune_episodes"] < row["sweep_episodes_covered"] / 3
    assert row["tune_answer"] in ("baseline", *row["candidates"])
    own = replay(LEGACY_PICK, priced_as_tune=False)  # the sweep's N alone: static-8 is the root with nothing slower
    assert math.isclose(own["tune_candidates"]["static-8"]["alpha"], ALPHA)


@pytest.mark.parametrize("folder", ["results/tune/drawer-close-v3-ddim-16", "legacy/results/tune/PushCube-v1-ddim-16"])
def test_a_committed_tune_run_replays_through_the_present_search_on_its_own_episodes(folder):
    t = replay_tune_run(Path(folder))
    lines = (ROOT / folder / "episodes.jsonl").read_text().splitlines()
    assert t["recorded_episodes"] == len(lines) and t["episodes"] <= len(lines)
    if t["complete"]:
        assert t["lacks"] is None and (t["answer"] == "baseline" or t["candidates"][t["answer"]]["status"] == "kept")
    else:
        mode = t["lacks"].split(" pairs ")[0]
        first = int(t["lacks"].split(" pairs ")[1].split("-")[0])
        assert not any(json.loads(x)["mode"] == mode and json.loads(x)["episode"] == first for x in lines)


@pytest.mark.parametrize(
    ("name", "block", "make"),
    [
        ("tune/simulation.json", SIMULATION_BLOCK, simulation_table),
        ("tune/replay.json", REPLAY_BLOCK, replay_table),
        ("calibrate/validation.json", VALIDATION_BLOCK, validation_table),
    ],
)
def test_the_results_readme_blocks_are_generated_from_the_committed_files(name, block, make):
    begin, end = markers(block)
    readme = (ROOT / "results/tune/README.md").read_text()
    data = json.loads((ROOT / "results" / name).read_text())
    assert readme.split(begin)[1].split(end)[0].strip() == make(data).strip()


def test_the_committed_simulation_meets_the_contract_on_every_problem():
    sim = json.loads((ROOT / "results/tune/simulation.json").read_text())
    for name, row in sim["problems"].items():
        assert row["error_rate"] <= ALPHA, f"{name}: {row['wrong']} of {row['runs']} answers lose more than the margin"
    assert sim["naive_repeated_looks_on_the_plateau"]["error_rate"] > 2 * ALPHA  # the problems have teeth


def test_a_validation_case_names_its_class_setting_and_which_generation_it_measured():
    def case(name: str, policy: str) -> str:
        return _case({"case": name, "policy": policy})

    assert case("PickCube-v1-ddim-16", "checkpoints/PickCube-v1") == "PickCube-v1 U-Net ddim-16"
    assert case("PushCube-v1-dit-dpm-5", "legacy/checkpoints/PushCube-v1-dit") == "PushCube-v1 DiT dpm-5 (first recipe)"
    # a replaced retraining's calibration lives beside its other results, as NAME-calibrate-REST
    assert (
        case("StackCube-v1-calibrate-ddim-16", "checkpoints/retrain-300/StackCube-v1")
        == "StackCube-v1 U-Net ddim-16 (checkpoints/retrain-300, replaced)"
    )
