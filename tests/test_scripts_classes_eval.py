"""scripts/classes_eval.sh: which evaluations it asks for (run with FASA=echo, so nothing is evaluated)."""

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def planned(*policies: str, **env: str) -> list[dict]:
    """Each `fasa eval` the script would run: its --base-steps, --modes and --out."""
    done = subprocess.run(
        ["bash", "scripts/classes_eval.sh", *policies],
        cwd=ROOT,
        env={**os.environ, "FASA": "echo", "NO_REPORT": "1", **env},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    runs = []
    for line in done.stdout.splitlines():
        words = line.split()
        assert words[0] == "eval", line
        modes = words[words.index("--modes") + 1 : words.index("--out")]
        runs.append({"k": int(words[words.index("--base-steps") + 1]), "modes": modes, "out": words[-1]})
    return runs


def statics(run: dict) -> list[str]:
    return [m for m in run["modes"] if m.startswith("static-") and not m.startswith("static-match")]


def test_a_transformer_gets_both_k_its_static_curve_and_the_probe_at_rdts_k():
    runs = planned("checkpoints/StackCube-v1-dit")
    assert [(r["k"], r["out"]) for r in runs] == [
        (5, "results/eval/StackCube-v1-dit-dpm-5"),
        (5, "results/eval/StackCube-v1-dit-dpm-5-probe"),
        (10, "results/eval/StackCube-v1-dit-dpm-10"),
    ]
    assert statics(runs[0]) == ["static-1", "static-2", "static-3"]
    assert statics(runs[2]) == ["static-1", "static-2", "static-3", "static-5"]
    adaptive = ["fasa", "fasa-plus", "fasa-force-free", "range-only", "step-only"]
    matches = ["static-match"] + [f"static-match:{mode}" for mode in adaptive[1:]]
    assert set(adaptive + matches) <= set(runs[0]["modes"]) and set(adaptive + matches) <= set(runs[2]["modes"])
    assert "probe" in runs[1]["modes"] and "fasa-plus-probe" in runs[1]["modes"]


def test_a_camera_flow_policy_runs_force_free_at_both_k_and_the_rest_only_when_asked():
    name = "checkpoints/PickCube-v1-rgb64-flow"
    first = planned(name)
    assert [(r["k"], r["out"]) for r in first] == [
        (10, "results/eval/PickCube-v1-rgb64-flow-euler-10-force-free"),
        (32, "results/eval/PickCube-v1-rgb64-flow-euler-32-force-free"),
    ]
    assert all("fasa-force-free" in r["modes"] and "static-match:fasa-force-free" in r["modes"] for r in first)

    every = planned(name, CAMERA_ALL="1")
    assert every[:2] == first
    rest = {r["out"].removeprefix("results/eval/PickCube-v1-rgb64-flow-euler-"): r for r in every[2:]}
    assert sorted(rest) == ["10", "10-probe", "32"]
    assert statics(rest["10"]) == ["static-1", "static-2", "static-3", "static-4", "static-6"]
    assert statics(rest["32"]) == []  # Euler's static-N does not depend on K: K=10's curve serves both
    measured = {"fasa", "fasa-force-free", "static-match", "static-match:fasa-force-free"}  # the -force-free folders'
    assert not measured & set(rest["10"]["modes"] + rest["32"]["modes"])


def test_a_state_flow_policy_gets_the_whole_curve_at_both_k():
    runs = planned("checkpoints/PushCube-v1-flow")
    by_k = {r["k"]: r for r in runs if not r["out"].endswith("-probe")}
    assert statics(by_k[10]) == ["static-1", "static-2", "static-3", "static-4", "static-6"]
    assert statics(by_k[32]) == ["static-1", "static-2", "static-3", "static-4", "static-6", "static-10"]


def test_a_checkpoint_of_no_known_class_is_refused():
    done = subprocess.run(
        ["bash", "scripts/classes_eval.sh", "checkpoints/PickCube-v1"],
        cwd=ROOT,
        env={**os.environ, "FASA": "echo", "NO_REPORT": "1"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "neither a -dit nor a -flow checkpoint" in done.stderr
