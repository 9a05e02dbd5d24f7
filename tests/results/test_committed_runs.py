"""Committed run folders still read as they were measured: a part-way tune run resumes as the same request, and a
run that names its engine under the old key summarizes it under the new one."""

import json
import shutil
from pathlib import Path

import pytest

from fasa.errors import UsageError
from fasa.eval.results import RUN_FILE
from fasa.results_io import ENGINE_KEY, OLD_ENGINE_KEY, load_run, recorded_engine

ROOT = Path(__file__).resolve().parents[2]
PART_WAY_TUNE = ROOT / "legacy/results/tune/StackCube-v1-ddim-16"
LEGACY_POLICY = Path("legacy/checkpoints/StackCube-v1")
"""A committed tune run stopped part-way, kept so that `fasa sweep experiments/tune.toml` resumes it; its run.json
names the engine under the old key, "unet"."""


def test_the_committed_part_way_tune_run_resumes_as_the_same_request(tmp_path, monkeypatch):
    import fasa.eval.tune as tune_module
    from fasa.eval.runner import worker_setup
    from fasa.eval.tune import TuneArgs, tune

    out = tmp_path / "tune"
    shutil.copytree(PART_WAY_TUNE, out)
    committed = json.loads((out / RUN_FILE).read_text())
    assert committed[OLD_ENGINE_KEY] == "onnxruntime" and ENGINE_KEY not in committed
    # its weights were retired to legacy/checkpoints: the copy names them where they are now, as a user resuming
    # it there would have to (the request is otherwise the committed one)
    assert committed["policy"] == "checkpoints/StackCube-v1"
    (out / RUN_FILE).write_text(json.dumps(committed | {"policy": str(LEGACY_POLICY)}))
    reopened = []
    monkeypatch.setattr(tune_module, "_tune_in", lambda folder, args, ev, meta: reopened.append((folder, ev)) or {})
    monkeypatch.chdir(ROOT)  # the run.json names its policy relative to the checkout
    for engine in (None, "onnxruntime"):  # as the sweep runs it, and with --engine left out
        tune(TuneArgs(task="StackCube-v1", policy=LEGACY_POLICY, sampler="ddim", base_steps=16, engine=engine, out=out))
    folder, ev = reopened[-1]
    assert len(folder.lines) == sum(1 for _ in (PART_WAY_TUNE / "episodes.jsonl").open())
    assert folder.run[OLD_ENGINE_KEY] == "onnxruntime" and ENGINE_KEY not in folder.run
    assert worker_setup(ev, folder.run).engine == "onnxruntime"
    with pytest.raises(UsageError, match="measured with the engine onnxruntime"):
        tune(
            TuneArgs(task="StackCube-v1", policy=LEGACY_POLICY, sampler="ddim", base_steps=16, engine="traced", out=out)
        )


def test_a_committed_run_summarizes_its_engine_under_engine():
    from fasa.eval.args import EvalArgs
    from fasa.eval.run_summary import eval_summary

    folder = ROOT / "legacy/results/engines/pickcube/onnxruntime"  # the first-recipe U-Net under ONNX Runtime
    summary, lines = load_run(folder)
    run = json.loads((folder / RUN_FILE).read_text())
    assert recorded_engine(summary) == summary[OLD_ENGINE_KEY] == recorded_engine(run) == "onnxruntime"
    args = EvalArgs(
        task=run["task"], modes=tuple(run["modes"]), episodes=run["episodes"], seed=run["seed"],
        policy=ROOT / run["policy"], sampler=run["sampler"], base_steps=run["base_steps"],
    )  # fmt: skip
    again = eval_summary(lines, run, args, {}, summary["wall_time_s"])
    assert again[ENGINE_KEY] == "onnxruntime" and OLD_ENGINE_KEY not in again
    assert again["modes"] == summary["modes"] and again["rollout"] == summary["rollout"]
