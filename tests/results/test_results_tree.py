"""The committed results agree with themselves and with the checkpoints they measured.

Every finished run folder under results/ and legacy/results/ (one with a summary.json and its
episodes.jsonl beside it) recomputes from its episodes with today's `summarize()`; each checkpoint's
manifest, shipped (checkpoints/) or retired (legacy/checkpoints/), quotes the baseline numbers of the
summary it names, measured on those very weights.
"""

import json
from pathlib import Path

import pytest

from fasa.eval.results import EPISODES_FILE, RUN_FILE, SUMMARY_FILE, load_run
from fasa.eval.summary import summarize
from fasa.io import weights_digest

ROOT = Path(__file__).resolve().parents[2]
LEGACY = ROOT / "legacy"
"""Retired checkpoints and the results that measured them, under the paths they had (legacy/README.md)."""
RESULT_ROOTS = (ROOT / "results", LEGACY / "results")
REQUEST = ("task", "policy", "sampler", "base_steps", "episodes", "seed")

MODE_KEYS = (
    "success_rate",
    "success_ci95",
    "episodes",
    "mean_steps",
    "median_steps",
    "latency_ms",
    "controller_us",
    "encode_ms",
    "speedup",
    "step_ratio",
    "requests",
    "success_diff_vs_baseline",
    "static_steps",
)
NEWER_KEYS = {"encode_ms"}
"""Keys a summary written before they were recorded lacks (compared only where present)."""


def _finished_runs() -> list[Path]:
    """Run folders with a summary, its episodes, and the request (in run.json or the summary)."""
    folders = []
    for path in sorted(p for root in RESULT_ROOTS for p in root.rglob(SUMMARY_FILE)):
        folder = path.parent
        if not (folder / EPISODES_FILE).exists():
            continue
        summary = json.loads(path.read_text())
        if (folder / RUN_FILE).exists() or all(key in summary for key in REQUEST):
            folders.append(folder)
    return folders


def _manifests() -> list[Path]:
    return [path for root in (ROOT, LEGACY) for path in sorted((root / "checkpoints").glob("*/manifest.json"))]


RUNS = _finished_runs()
MANIFESTS = _manifests()


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _search_lines(folder: Path, lines: list[dict]) -> tuple[list[dict], list[dict]]:
    """A tune folder's search episodes (below its pair cap) and its confirmation's (from the cap on); every other
    run's episodes are all its own."""
    run_path = folder / RUN_FILE
    cap = json.loads(run_path.read_text()).get("max_pairs") if run_path.exists() else None
    if cap is None or not (folder / "schedule.json").exists():
        return lines, []
    return [x for x in lines if x["episode"] < cap], [x for x in lines if x["episode"] >= cap]


def _assert_close(stored, recomputed, where: str) -> None:
    """Numbers equal to rel 1e-9, everything else exactly, recursing into dicts and lists."""
    if isinstance(stored, dict):
        assert isinstance(recomputed, dict) and set(recomputed) == set(stored), where
        for key in stored:
            _assert_close(stored[key], recomputed[key], f"{where}.{key}")
    elif isinstance(stored, list):
        assert isinstance(recomputed, list) and len(recomputed) == len(stored), where
        for i, (a, b) in enumerate(zip(stored, recomputed, strict=True)):
            _assert_close(a, b, f"{where}[{i}]")
    elif isinstance(stored, (int, float)) and not isinstance(stored, bool):
        assert recomputed == pytest.approx(stored, rel=1e-9, abs=1e-12), where
    else:
        assert recomputed == stored, where


def test_the_results_tree_has_finished_runs_and_the_checkpoints_manifests():
    assert RUNS, f"no {SUMMARY_FILE} with an {EPISODES_FILE} beside it under {ROOT / 'results'}"
    assert any(folder.is_relative_to(LEGACY) for folder in RUNS), f"no finished run under {LEGACY / 'results'}"
    assert MANIFESTS, f"no checkpoints/*/manifest.json under {ROOT}"


@pytest.mark.parametrize("folder", RUNS, ids=[_rel(f) for f in RUNS])
def test_summary_recomputes_from_its_episodes(folder):
    summary, lines = load_run(folder)
    lines, _ = _search_lines(folder, lines)  # a tune's summary is its search's; its confirmation is summarized apart
    run = {key: summary[key] for key in REQUEST}
    run["machine"] = summary.get("machine")
    run["modes"] = list(summary["modes"])
    recomputed = summarize(lines, run)
    assert list(recomputed["modes"]) == list(summary["modes"])  # every summarized mode has its episodes
    for key in (*REQUEST, "machine"):
        assert recomputed[key] == summary.get(key)
    for mode, stored in summary["modes"].items():
        for key in MODE_KEYS:
            if key in NEWER_KEYS and key not in stored:
                continue
            # static_steps and the paired difference must be present in both or in neither
            assert (key in stored) == (key in recomputed["modes"][mode]), f"{mode}.{key}"
            if key in stored:
                _assert_close(stored[key], recomputed["modes"][mode][key], f"{mode}.{key}")


@pytest.mark.parametrize("folder", RUNS, ids=[_rel(f) for f in RUNS])
def test_finished_run_holds_every_paired_episode_once(folder):
    """Each mode ran episodes 0..N-1 on env seeds seed + episode; run.json asked for what the summary says; a tune's
    confirmation ran each attempt's block once, its baseline and candidate on the seeds schedule.json records."""
    summary, lines = load_run(folder)
    lines, confirming = _search_lines(folder, lines)
    if confirming:
        attempts = json.loads((folder / "schedule.json").read_text())["confirmation"]["attempts"]
        expected = sorted(
            (mode, i, summary["seed"] + i)
            for a in attempts
            for i in range(a["episodes"][0], a["episodes"][1] + 1)
            for mode in ("baseline", a["mode"])
        )
        assert sorted((x["mode"], x["episode"], x["seed"]) for x in confirming) == expected
    n = summary["episodes"]
    sequential = (folder / "schedule.json").exists()  # `fasa tune` stops each candidate where its evidence suffices
    for mode in summary["modes"]:
        own = sorted((x["episode"], x["seed"]) for x in lines if x["mode"] == mode)
        ran = len(own) if sequential else n
        assert own == [(i, summary["seed"] + i) for i in range(ran)], mode
        assert ran <= n, mode
    assert {x["mode"] for x in lines} == set(summary["modes"])
    if (folder / RUN_FILE).exists():
        run = json.loads((folder / RUN_FILE).read_text())
        assert {key: run.get(key) for key in REQUEST} == {key: summary[key] for key in REQUEST}
        if sequential:  # run.json declares every candidate; the summary holds those the search ran
            assert set(summary["modes"]) <= set(run["modes"])
        else:
            assert run["modes"] == list(summary["modes"])


@pytest.mark.parametrize("folder", RUNS, ids=[_rel(f) for f in RUNS])
def test_a_run_under_results_measured_the_weights_its_policy_folder_holds_now(folder):
    """A result that names a checkpoint folder measured the weights shipped there (run.json's hash); results of
    weights no longer shipped live under legacy/results."""
    run_path = folder / RUN_FILE
    run = json.loads(run_path.read_text()) if run_path.exists() else {}
    policy, digest = run.get("policy"), run.get("weights")
    if folder.is_relative_to(LEGACY):
        return
    if not digest or not str(policy).startswith("checkpoints/") or not (ROOT / policy).is_dir():
        return  # no hash recorded (older runs), or a policy that is not a checkpoint (a training run's)
    assert digest == weights_digest(ROOT / policy), f"{_rel(folder)} measured other weights than {policy} holds"


@pytest.mark.parametrize("manifest_path", MANIFESTS, ids=[_rel(p) for p in MANIFESTS])
def test_manifest_quotes_its_baseline_summary(manifest_path):
    manifest = json.loads(manifest_path.read_text())
    quoted = manifest["baseline"]
    retired = manifest_path.is_relative_to(LEGACY)
    # a retired checkpoint's results moved with it, under legacy/ and the same relative path
    results_root = ("legacy", "results") if retired else ("results",)
    # a suite's policy (MT10) quotes one baseline per task, each with the sampler, K and seeds of the whole
    measured = {task: quoted | one for task, one in quoted["per_task"].items()} if "per_task" in quoted else {}
    for task, one in measured.items() or [(manifest["task"], quoted)]:
        results = Path(one["results"])
        # a shipped policy's baseline is under results/baseline, or where its retraining measured it before it
        # was promoted (results/recipe); never under legacy/
        assert not results.is_absolute() and results.parts[: len(results_root)] == results_root, one["results"]
        assert results.parts[len(results_root)] in ("baseline", "recipe"), one["results"]
        path = ROOT / results
        assert path.is_file(), one["results"]
        assert path.resolve().is_relative_to(ROOT.joinpath(*results.parts[: len(results_root) + 1]).resolve())
        summary = json.loads(path.read_text())
        baseline = summary["modes"]["baseline"]
        assert one["success_once"] == baseline["success_rate"]
        assert one["success_ci95"] == baseline["success_ci95"]
        assert one["episodes"] == baseline["episodes"] == summary["episodes"]
        assert one["env_seeds"] == [summary["seed"], summary["seed"] + summary["episodes"] - 1]
        assert (one["sampler"], one["steps"]) == (summary["sampler"], summary["base_steps"])
        run_path = path.parent / RUN_FILE
        run = json.loads(run_path.read_text()) if run_path.exists() else {}
        if run_path.exists():  # the episode cap it was measured with, if any
            assert one.get("max_episode_steps") == run.get("max_episode_steps")
        # measured on this very checkpoint, for its task: by the weights' hash where run.json records it, else
        # by the folder the run named (a retired one by the path it had then, checkpoints/NAME)
        if run.get("weights"):
            assert run["weights"] == weights_digest(manifest_path.parent), "measured other weights"
        else:
            named = manifest_path.parent.relative_to(LEGACY if retired else ROOT).as_posix()
            assert summary["policy"] == named
        assert summary["task"] == task


def _episodes(folder: str, mode: str, root: Path = ROOT) -> dict[int, tuple]:
    """What one mode did in each episode of a committed run: success, env steps, steps and signals per request."""
    _, lines = load_run(root / "results" / "eval" / folder)
    keys = ("success", "env_steps", "steps", "motion_index", "delta_vision")
    return {x["episode"]: tuple(str(x[key]) for key in keys) for x in lines if x["mode"] == mode}


@pytest.mark.parametrize("policy", ["PickCube-v1-flow", "PushCube-v1-flow"])
def test_eulers_n_steps_give_the_same_episodes_at_any_k(policy):
    """Why the camera flow policy's K=32 folder runs no static curve: K=10's serves both K (measured on the
    first-recipe flow policies, whose runs at both K are under legacy/)."""
    at_10, at_32 = f"{policy}-euler-10", f"{policy}-euler-32"
    for n in (1, 2, 3, 4, 6):
        assert _episodes(at_10, f"static-{n}", LEGACY) == _episodes(at_32, f"static-{n}", LEGACY), n
    assert _episodes(at_10, "baseline", LEGACY) == _episodes(at_32, "static-10", LEGACY)


def test_the_camera_baseline_repeats_episode_for_episode_in_a_later_run():
    """The camera flow policy's K=10 baseline, run in two folders sessions apart, gives the same episodes."""
    first = _episodes("PickCube-v1-rgb64-flow-euler-10-force-free", "baseline")
    assert len(first) == 100 and first == _episodes("PickCube-v1-rgb64-flow-euler-10", "baseline")
