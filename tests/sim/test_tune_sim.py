"""`fasa tune` in the real simulator, at a tiny budget: the shipped PickCube U-Net on DDIM K=16, one static
candidate, episodes cut at 10 env steps (no episode succeeds that soon, so every pair ties and the candidate is
kept at a wide margin after a few looks), then confirmed on 5 fresh pairs. Then the run is cut back as a kill would
leave it (inside the confirmation) and resumed, and the schedule it wrote runs through `fasa eval --schedule`."""

from __future__ import annotations

import json

import pytest

from fasa.cli import main
from fasa.modes import static_config
from fasa.paths import find_policy
from fasa.schedule_file import folder_sha256, read_schedule

pytestmark = pytest.mark.sim
PICK = find_policy("PickCube-v1")


def tune_argv(out) -> list[str]:
    return [
        "tune", "--task", "PickCube-v1", "--policy", str(PICK), "--sampler", "ddim", "--base-steps", "16",
        "--candidates", "static-8", "--margin", "20", "--max-pairs", "30", "--block", "5",
        "--max-episode-steps", "10", "--confirm-pairs", "5", "--out", str(out),
    ]  # fmt: skip


@pytest.mark.skipif(PICK is None, reason="needs the shipped PickCube policy")
def test_tune_writes_a_schedule_resumes_after_a_kill_and_the_schedule_runs_in_eval(maniskill, tmp_path):
    out = tmp_path / "tune"
    main(tune_argv(out))
    schedule = read_schedule(out / "schedule.json")
    assert schedule.mode == "static-8" and schedule.config == static_config(16, 8)
    assert schedule.weights_sha256 == folder_sha256(PICK)
    lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    evidence = schedule.data["evidence"]
    # every pair tied: kept once the always-valid lower bound passed -20 points, at the look of 25 pairs
    assert evidence["pairs"] == 25 and evidence["paired_difference"] == 0.0
    assert -0.2 <= evidence["lower_bound"] <= 0.0 and evidence["episodes_spent"] == len(lines) == 60
    assert evidence["seeds"] == [5000, 5024] and evidence["step_ratio"] == 2.0 and evidence["latency_ratio"] > 0
    # the confirmation: 5 fresh pairs after the search's pair cap (episodes 30-34, seeds 5030-5034), interleaved
    confirmation = schedule.data["confirmation"]
    assert confirmation["confirmed"] and confirmation["answer"] == "static-8"
    (attempt,) = confirmation["attempts"]
    assert attempt["seeds"] == [5030, 5034] and attempt["pairs"] == 5 and attempt["confirmed"]
    assert [(x["mode"], x["episode"]) for x in lines[50:52]] == [("baseline", 30), ("static-8", 30)]
    assert schedule.data["candidates"]["static-8"]["kept"]
    assert schedule.data["monotonicity"]["monotone"]
    assert (out / "tune.png").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tune"]["answer"] == "static-8" and summary["modes"]["static-8"]["mean_steps"] == 8.0

    # a kill leaves episodes.jsonl part written and no summary: the same command finishes the same search
    (out / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines[:55]))
    for name in ("summary.json", "schedule.json"):
        (out / name).unlink()
    main(tune_argv(out))
    again = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert again[:55] == lines[:55]
    assert [(x["mode"], x["episode"], x["success"]) for x in again] == [
        (x["mode"], x["episode"], x["success"]) for x in lines
    ]
    assert read_schedule(out / "schedule.json").data["evidence"]["pairs"] == 25
    assert read_schedule(out / "schedule.json").data["confirmation"] == confirmation

    # a finished folder with other search settings is refused
    with pytest.raises(SystemExit):
        main([*tune_argv(out)[:-2], "--margin", "10", "--out", str(out)])

    evaluation = tmp_path / "eval"
    main([
        "eval", "--task", "PickCube-v1", "--policy", str(PICK), "--schedule", str(out / "schedule.json"),
        "--modes", "baseline", "--episodes", "1", "--max-episode-steps", "10", "--out", str(evaluation),
    ])  # fmt: skip
    modes = json.loads((evaluation / "summary.json").read_text())["modes"]
    assert modes[f"schedule:{out / 'schedule.json'}"]["mean_steps"] == 8.0 and modes["baseline"]["mean_steps"] == 16.0
