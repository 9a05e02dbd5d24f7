"""`fasa eval --backend ray` gives the process pool's episodes, appends them as they finish, and resumes.

A local Ray instance of two CPUs runs short PickCube-v1 episodes of the shipped policy at a few
DDIM steps; their lines must equal the process pool's, but for the timing fields.
"""

import json
import shutil
from pathlib import Path

import pytest

from fasa.eval.evaluate import EvalArgs, evaluate
from fasa.eval.results import EPISODES_FILE, RUN_FILE, SUMMARY_FILE

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.sim
POLICY = Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1"
TIMING = ("latency_ms", "controller_us", "encode_ms")
COMMON = dict(task="PickCube-v1", modes=("baseline", "fasa"), episodes=2, sampler="ddim", base_steps=4, policy=POLICY)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _lines(folder: Path) -> dict:
    """The episode lines by (mode, episode), without their timing fields."""
    lines = [json.loads(x) for x in (folder / EPISODES_FILE).read_text().splitlines()]
    return {(x["mode"], x["episode"]): {k: v for k, v in x.items() if k not in TIMING} for x in lines}


def test_ray_runs_the_process_pools_episodes_and_resumes_a_killed_run(maniskill, local_ray, tmp_path):
    local = evaluate(EvalArgs(workers=1, out=tmp_path / "process", **COMMON))
    expected = _lines(tmp_path / "process")
    assert len(expected) == 4
    # a run killed after its first episode (run.json and one line, no summary), finished on Ray's two actors
    folder = tmp_path / "ray"
    folder.mkdir()
    shutil.copy(tmp_path / "process" / RUN_FILE, folder / RUN_FILE)
    first = (tmp_path / "process" / EPISODES_FILE).read_text().splitlines()[0]
    (folder / EPISODES_FILE).write_text(first + "\n")
    remote = evaluate(EvalArgs(backend="ray", workers=2, out=folder, **COMMON))
    assert _lines(folder) == expected  # the three episodes Ray ran are the process pool's, timing aside
    assert (folder / EPISODES_FILE).read_text().splitlines()[0] == first  # the old line is kept, not rerun
    assert len(json.loads((folder / RUN_FILE).read_text())["resumes"]) == 1 and (folder / SUMMARY_FILE).exists()
    assert remote["backend"] == "ray" and local["backend"] == "process"
    for mode in COMMON["modes"]:
        assert remote["modes"][mode]["success_rate"] == local["modes"][mode]["success_rate"]
        assert remote["modes"][mode]["mean_steps"] == local["modes"][mode]["mean_steps"]


def test_the_backend_options_are_checked():
    from fasa.errors import UsageError

    with pytest.raises(UsageError, match="--backend must be one of"):
        EvalArgs(backend="dask", **COMMON)
    with pytest.raises(UsageError, match="--address is for --backend ray"):
        EvalArgs(address="auto", **COMMON)
