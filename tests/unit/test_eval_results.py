"""Run folders (fasa.eval.results): one writer at a time; the engine a run records, under its old name too."""

import json
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import pytest

from fasa.errors import UsageError
from fasa.eval.results import REQUEST_KEYS, RUN_FILE, SUMMARY_FILE, open_run
from fasa.results_io import ENGINE_KEY, OLD_ENGINE_KEY, recorded_engine

REQUEST = {
    "task": "PickCube-v1",
    "policy": "checkpoints/x",
    "sampler": "ddim",
    "base_steps": 10,
    "episodes": 2,
    "seed": 1000,
    "modes": ["baseline"],
    "max_episode_steps": None,
    "policy_format": "fasa",
}


def test_a_folder_another_process_writes_is_refused_until_it_ends(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
            import sys
            from fasa.eval.results import open_run
            folder = open_run({str(tmp_path)!r}, {REQUEST!r}, None)
            print("held", flush=True)
            sys.stdin.readline()
        """),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(UsageError, match=rf"is being written by fasa eval \(pid {holder.pid}\)"):
            open_run(tmp_path, REQUEST, None)
    finally:
        holder.communicate("\n", timeout=60)
    folder = open_run(tmp_path, REQUEST, None)  # the holder ended: its lock went with it
    assert (tmp_path / RUN_FILE).exists() and folder.lines == []
    folder.release()


def test_a_released_folder_reopens_in_the_same_process(tmp_path):
    first = open_run(tmp_path, REQUEST, None)
    with pytest.raises(UsageError, match="is being written"):
        open_run(tmp_path, REQUEST, None)
    first.release()
    open_run(tmp_path, REQUEST, None).release()


def test_a_refused_request_does_not_keep_the_lock(tmp_path):
    open_run(tmp_path, REQUEST, None).release()
    with pytest.raises(UsageError, match="holds a different evaluation"):
        open_run(tmp_path, {**REQUEST, "episodes": 3}, None)
    open_run(tmp_path, REQUEST, None).release()


def test_a_finished_folder_is_read_without_the_lock(tmp_path):
    open_run(tmp_path, REQUEST, None).release()
    (tmp_path / SUMMARY_FILE).write_text("{}")
    holder = open_run(tmp_path, REQUEST, None)
    assert holder.lock is None and open_run(tmp_path, REQUEST, None).finished  # two readers at once


def test_an_evaluation_that_fails_lets_go_of_its_folder(tmp_path, monkeypatch):
    import fasa.eval.evaluate as evaluate_module
    from fasa.eval.evaluate import EvalArgs

    def fail(folder, args, meta):
        raise RuntimeError("the simulator went away")

    monkeypatch.setattr(evaluate_module, "_evaluate_in", fail)
    args = EvalArgs(
        task="PickCube-v1", episodes=1, modes=["baseline"], out=tmp_path, sampler="ddim", base_steps=4, engine="traced"
    )
    with pytest.raises(RuntimeError, match="went away") as caught:  # its traceback keeps the frames alive,
        evaluate_module.evaluate(args)  # as a notebook's last error would
    assert caught.traceback
    request = json.loads((tmp_path / RUN_FILE).read_text())
    open_run(tmp_path, {key: request.get(key) for key in REQUEST_KEYS}, None).release()  # not held any more


def test_a_run_records_its_weights_and_refuses_to_resume_with_others(tmp_path):
    from fasa.io import weights_digest

    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"weights one")
    first = weights_digest(policy)
    assert first.startswith("sha256:") and len(first) == len("sha256:") + 16
    run = tmp_path / "run"
    open_run(run, REQUEST, None, first).release()
    assert json.loads((run / RUN_FILE).read_text())["weights"] == first
    (policy / "model.safetensors").write_bytes(b"weights two")
    second = weights_digest(policy)
    assert second != first
    with pytest.raises(UsageError, match=f"measured with the weights {first}; .* holds {second} now"):
        open_run(run, REQUEST, None, second)
    open_run(run, REQUEST, None, first).release()  # the same weights resume
    assert weights_digest(tmp_path / "run") is None  # no weights files: nothing to name


def test_a_new_run_records_its_engine_under_engine(tmp_path):
    open_run(tmp_path, REQUEST, "onnxruntime").release()
    run = json.loads((tmp_path / RUN_FILE).read_text())
    assert run[ENGINE_KEY] == "onnxruntime" and OLD_ENGINE_KEY not in run
    open_run(tmp_path, REQUEST, None).release()  # a new run's record resumes as well
    assert recorded_engine(json.loads((tmp_path / RUN_FILE).read_text())) == "onnxruntime"


def test_an_old_run_that_names_its_engine_unet_resumes_on_that_engine(tmp_path):
    from fasa.eval.rollout import ROLLOUT_VERSION
    from fasa.eval.runner import worker_setup

    old = {**REQUEST, OLD_ENGINE_KEY: "onnxruntime", "rollout": ROLLOUT_VERSION}
    (tmp_path / RUN_FILE).write_text(json.dumps(old))
    with pytest.raises(UsageError, match="measured with the engine onnxruntime; resuming it traced would mix"):
        open_run(tmp_path, REQUEST, "traced")
    for asked in (None, "onnxruntime"):  # left out, or the same engine: resumed
        folder = open_run(tmp_path, REQUEST, asked)
        folder.release()
    run = json.loads((tmp_path / RUN_FILE).read_text())
    assert run[OLD_ENGINE_KEY] == "onnxruntime" and ENGINE_KEY not in run and len(run["resumes"]) == 2  # kept as it was
    args = SimpleNamespace(
        policy_dir="checkpoints/x", sampler="ddim", base_steps=10, task="PickCube-v1", threads=1, device="cpu",
        policy_format="fasa", max_episode_steps=None, server=None, api_key=None, server_timeout=60.0,
    )  # fmt: skip
    setup = worker_setup(args, folder.run)
    assert (setup.engine, setup.trace) == ("onnxruntime", False)
    assert recorded_engine({}) is None and recorded_engine({}, "eager") == "eager"  # runs from before the field
