"""`fasa bench` (`make bench`): the shipped PickCube policy's baseline against the schedule `fasa tune` chose for it
(the committed results/tune/PickCube-v1-ddim-16/schedule.json), after that file's evidence; where no tuned
schedule fits (none, another sampler or K, or tuned for other weights), one line says why and the knee sweeps' modes
run instead. The simulator run is a tiny budget."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from fasa.cli import BenchArgs, bench_plan, main, tuned_schedule_file
from fasa.errors import UsageError
from fasa.paths import find_policy
from fasa.schedule_file import folder_sha256, read_schedule

PICK = find_policy("PickCube-v1")
COMMITTED = tuned_schedule_file("PickCube-v1")
pytestmark = pytest.mark.skipif(
    PICK is None or not COMMITTED.is_file(), reason="needs the shipped PickCube policy and its committed tune"
)


@pytest.fixture
def tuned_path(tmp_path) -> Path:
    """The committed tune where it was tuned on the shipped weights; else the same file (its search and evidence)
    as `fasa tune` would have written it for them, so that the plan's own path is tested either way."""
    if folder_sha256(PICK) == read_schedule(COMMITTED).weights_sha256:
        return COMMITTED
    data = json.loads(COMMITTED.read_text())
    data["policy"] = data["policy"] | {"path": str(PICK), "weights_sha256": folder_sha256(PICK)}
    path = tmp_path / "tune" / "PickCube-v1-ddim-16" / "schedule.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(data))
    return path


def test_bench_runs_the_baseline_against_the_tuned_schedule_after_its_evidence(tuned_path):
    plan = bench_plan(BenchArgs(), PICK, tuned_path)
    tuned = read_schedule(tuned_path)
    assert (plan.sampler, plan.base_steps) == (tuned.sampler, tuned.base_steps) == ("ddim", 16)
    assert plan.modes == ("baseline", f"schedule:{tuned_path}")
    evidence = tuned.data["evidence"]
    (note,) = plan.notes
    assert f"{tuned_path}: {tuned.mode} on ddim K=16" in note
    assert f"chosen: {tuned.mode} " in note and f"step ratio {evidence['step_ratio']:.2f}x" in note
    assert f"paired difference {100 * evidence['paired_difference']:+.1f} points" in note
    assert f"lower bound {100 * evidence['lower_bound']:+.1f}" in note
    assert f"{evidence['episodes_spent']} episodes in all" in note


def test_a_committed_schedule_tuned_for_other_weights_gives_way_in_one_line(tuned_path, tmp_path):
    data = json.loads(tuned_path.read_text())
    data["policy"]["weights_sha256"] = "0" * 64  # as a tune of the weights the checkpoint held before
    other = tmp_path / "other" / "schedule.json"
    other.parent.mkdir()
    other.write_text(json.dumps(data))
    plan = bench_plan(BenchArgs(), PICK, other)
    (note,) = plan.notes
    assert note.startswith(f"fasa bench: {other} was tuned for other weights than {PICK}'s; running baseline, fasa")
    assert "\n" not in note and not any(m.startswith("schedule:") for m in plan.modes)


def test_a_committed_schedule_never_confirmed_gives_way_in_one_line(tuned_path, tmp_path):
    data = json.loads(tuned_path.read_text())
    data.pop("confirmation")  # as a search finished before tunes ended with a confirmation
    unconfirmed = tmp_path / "unconfirmed" / "schedule.json"
    unconfirmed.parent.mkdir()
    unconfirmed.write_text(json.dumps(data))
    plan = bench_plan(BenchArgs(), PICK, unconfirmed)
    assert f"schedule:{unconfirmed}" not in plan.modes and plan.modes[:2] == ("baseline", "fasa")
    (note,) = plan.notes
    assert "not confirmed on fresh seeds" in note


@pytest.mark.parametrize(
    ("options", "why"),
    [
        ({"base_steps": 3}, "{} was tuned on ddim K=16, not ddim K=3"),
        ({"sampler": "dpm"}, "{} was tuned on ddim K=16, not dpm K=16"),
    ],
)
def test_a_schedule_tuned_on_another_sampler_or_k_gives_way_in_one_line(options, why, tuned_path):
    why = why.format(tuned_path)
    plan = bench_plan(BenchArgs(**options), PICK, tuned_path)
    (note,) = plan.notes
    assert note.startswith(f"fasa bench: {why}; running baseline, fasa") and "\n" not in note
    assert plan.modes[:2] == ("baseline", "fasa") and not any(m.startswith("schedule:") for m in plan.modes)
    assert (plan.sampler, plan.base_steps) == (options.get("sampler", "ddim"), options.get("base_steps", 16))


def test_without_the_tuned_schedule_it_says_so_and_runs_the_policys_own_baseline(tmp_path):
    missing = tmp_path / "tune" / "PickCube-v1-ddim-16" / "schedule.json"
    plan = bench_plan(BenchArgs(), PICK, missing)
    (note,) = plan.notes
    assert note.startswith(f"fasa bench: no tuned schedule at {missing}; running baseline, fasa") and "\n" not in note
    assert (plan.sampler, plan.base_steps) == ("ddpm", 100)  # the one rule: the policy's own


def test_a_schedule_given_is_run_and_checked_never_replaced(tmp_path):
    from test_schedule import schedule_for

    given = schedule_for(PICK, tmp_path / "schedule.json")  # written by hand: no search to show
    plan = bench_plan(BenchArgs(schedule=given), PICK)
    assert plan.modes == ("baseline", f"schedule:{given}") and plan.notes[0].endswith("(its file records no search)")
    assert bench_plan(BenchArgs(schedule=given, base_steps=3), PICK).modes[1] == f"schedule:{given}"  # eval refuses
    with pytest.raises(UsageError, match="schedule file not found"):
        bench_plan(BenchArgs(schedule=tmp_path / "none.json"), PICK)
    assert bench_plan(BenchArgs(modes=("baseline", "static-4")), PICK).modes == ("baseline", "static-4")


def test_the_synthetic_bench_needs_no_k(capsys):
    main(["bench", "--synthetic"])
    assert "K = 16" in capsys.readouterr().out


@pytest.mark.sim
def test_bench_runs_the_tuned_schedule_in_the_simulator(maniskill, tmp_path, capsys, tuned_path):
    out = tmp_path / "bench"
    given = [] if tuned_path == COMMITTED else ["--schedule", str(tuned_path)]  # the committed one, where it fits
    main(["bench", "--episodes", "1", "--workers", "1", "--out", str(out), *given])
    printed = capsys.readouterr().out
    tuned = read_schedule(tuned_path)
    assert printed.index("chosen: ") < printed.index("per-episode traces and summary.json")
    assert "confirmation of " in printed and "compound speedup against the baseline (ddim K=16) on traced" in printed
    summary = json.loads((out / "summary.json").read_text())
    mode = f"schedule:{tuned_path}"
    assert set(summary["modes"]) == {"baseline", mode} and (summary["sampler"], summary["base_steps"]) == ("ddim", 16)
    if tuned.mode.startswith("static-"):  # the committed one is: every request at its N
        assert summary["modes"][mode]["mean_steps"] == int(tuned.mode.removeprefix("static-"))
    digest = hashlib.sha256(Path(tuned_path).read_bytes()).hexdigest()
    assert summary["schedule_sha256"] == json.loads((out / "run.json").read_text())["schedule_sha256"] == {mode: digest}
