"""The measurements that run the simulator, at a tiny budget: `fasa timing-costs ray-scaling` (real Ray, real
episodes) through the old shell script, and `fasa loadtest-record` through the old Python script."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
TASK = "PickCube-v1"


@pytest.mark.slow
def test_the_old_ray_scaling_script_times_ray_on_one_and_two_cpus(maniskill, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray" / "scaling.json"
    # not a TMPDIR of the test's own: Ray keeps its sockets there, and their paths must stay short
    runs = set(Path(tempfile.gettempdir()).glob("fasa-ray-scaling-*"))
    # the script runs whatever $FASA names: the fasa of the environment running this test
    env = dict(os.environ, FASA=str(Path(sys.executable).parent / "fasa"))
    result = subprocess.run(
        ["bash", "scripts/ray_scaling.sh", "--episodes", "1", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    written = json.loads(out.read_text())
    assert written == json.loads(result.stdout)
    # the keys of the committed figure, legacy/results/ray/scaling.json, and the command that made it
    legacy = json.loads((ROOT / "legacy/results/ray/scaling.json").read_text())
    assert set(legacy) <= set(written) and set(written) - set(legacy) == {"command", "machine"}
    assert written["1_cpu"]["wall_s"] > 0 and written["2_cpu"]["wall_s"] > 0
    assert written["ratio_1_over_2"] == pytest.approx(written["1_cpu"]["wall_s"] / written["2_cpu"]["wall_s"], abs=0.01)
    assert len(written["load_average_after"]) == 3
    assert written["command"] == (
        f"fasa timing-costs ray-scaling --task {TASK} --policy checkpoints/{TASK} --episodes 1"
    )
    # the runs' folder is gone: only the timing is kept
    assert set(Path(tempfile.gettempdir()).glob("fasa-ray-scaling-*")) <= runs


@pytest.mark.slow
def test_the_old_recording_script_records_what_loadtest_replays(maniskill, tmp_path):
    from fasa.data.demos import generate_demos
    from fasa.serve.loadtest import load_episodes

    generate_demos(TASK, num_demos=1, root=tmp_path / "demos")
    out = tmp_path / "episodes.npz"
    demos = tmp_path / "demos" / TASK
    result = subprocess.run(
        [sys.executable, "scripts/record_serve_episodes.py", "--demos", str(demos), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    episodes, meta = load_episodes(out)
    config = json.loads((ROOT / "checkpoints" / TASK / "config.json").read_text())["config"]
    assert len(episodes) == meta["episodes"] == 1 and meta["task"] == TASK
    (episode,) = episodes
    requests = len(episode)
    assert requests == meta["requests"] > 0 and f"1 episodes, {requests} requests" in result.stdout
    assert episode.state.shape == (requests, config["obs_horizon"], config["obs_dim"])
    assert episode.force.shape == (requests, 6) and np.isfinite(episode.force).all()
    assert meta["command"] == f"fasa loadtest-record --task {TASK} --demos {demos} --out {out}"
