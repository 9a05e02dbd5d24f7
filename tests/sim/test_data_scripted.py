"""Meta-World scripted-expert demonstrations: success-filtered, seeded, in load_demos's format, and a suite's
multi-task training set with the task one-hot."""

import json

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def test_scripted_demos_replay_to_success_from_their_seeds(metaworld, tmp_path, capsys):
    from fasa.data.demos import META_FILE, generate_demos, load_demos
    from fasa.envs.registry import make_adapter

    folder = generate_demos("metaworld/reach-v3", 2, tmp_path, start_seed=3)
    assert folder == tmp_path / "reach-v3"
    observations, actions, meta = load_demos(folder)
    assert len(observations) == len(actions) == 2 == meta["converted"]
    assert meta["request"] == {"env_id": "reach-v3", "num_demos": 2, "start_seed": 3, "obs_mode": "state"}
    assert meta["kept_seeds"] == [3, 4] and meta["expert_success_rate"] == 1.0
    episodes = json.loads((folder / "scripted.state.json").read_text())["episodes"]
    env = make_adapter("reach-v3")
    for obs, act, episode in zip(observations, actions, episodes, strict=True):
        assert obs.shape == (len(act) + 1, 57) and act.shape[1] == 4 and np.abs(act).max() <= 1
        frames, success = [env.reset(episode["seed"])], []
        for action in act:
            step = env.step(action)
            frames.append(step.frame)
            success.append(step.success)
        np.testing.assert_array_equal(np.stack(frames), obs)  # the recorded seed gives the recorded episode
        assert success[-1] and not any(success[:-1]), "each demonstration ends at its first success"
    env.close()
    generate_demos("reach-v3", 2, tmp_path, start_seed=3)
    assert "reusing 2 demonstrations" in capsys.readouterr().out
    assert (folder / META_FILE).exists() and not (tmp_path / "reach-v3.partial").exists()


def test_a_suite_trains_one_policy_with_the_task_one_hot(metaworld, tmp_path):
    from fasa.cli import main
    from fasa.envs.registry import MT10
    from fasa.policies.diffusion_policy.training import build_model, load_demonstrations
    from fasa.train import TrainArgs

    main(["data", "--suite", "MT10", "--num-demos", "1", "--root", str(tmp_path)])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(MT10)
    demos = load_demonstrations(TrainArgs(task="MT10", demos=tmp_path))
    assert demos.tasks == MT10 and len(demos.observations) == 10
    for index, obs in enumerate(demos.observations):
        assert obs.shape[1] == 57 + 10
        np.testing.assert_array_equal(obs[:, 57:], np.tile(np.eye(10, dtype=np.float32)[index], (len(obs), 1)))
    model, _ = build_model(TrainArgs(task="MT10", demos=tmp_path, down_dims=(16, 32, 64)), demos)
    assert model.config.task_embedding == "onehot" and model.config.tasks == MT10
    encoding = model.encode(demos.observations[2][:2])
    assert encoding.vision.shape == (57 - 18,), "the one-hot is no part of FASA's visual feature"


def test_a_suite_policy_ships_with_a_baseline_on_each_task(metaworld, tmp_path, capsys):
    from fasa.cli import main
    from fasa.envs.registry import MT10
    from fasa.io import read_json_object

    demos, run, dest, results = (tmp_path / name for name in ("demos", "run", "checkpoints", "results"))
    main(["data", "--suite", "MT10", "--num-demos", "1", "--root", str(demos)])
    tiny = ["--iterations", "2", "--batch-size", "4", "--down-dims", "8", "16", "--warmup", "1", "--threads", "1"]
    main(
        ["train", "--task", "MT10", "--demos", str(demos), "--out", str(run), "--sampler", "ddim", "--base-steps", "2"]
        + tiny
    )
    ship = ["ship", "--task", "MT10", "--run", str(run), "--dest", str(dest), "--results", str(results)]
    main([*ship, "--episodes", "1", "--max-episode-steps", "40"])
    manifest = read_json_object(dest / "MT10" / "manifest.json")
    # the demonstrations came from another root than fasa data's default: both commands name it
    assert manifest["commands"]["data"] == f"fasa data --suite MT10 --num-demos 1 --root {demos}"
    assert f"--demos {demos}" in manifest["commands"]["train"]
    assert manifest["commands"]["train"].startswith("fasa train --task MT10 --iterations 2 --batch-size 4")
    per_task = manifest["baseline"]["per_task"]
    assert list(per_task) == list(MT10) and manifest["baseline"]["steps"] == 2
    assert manifest["baseline"]["max_episode_steps"] == 40 and "--max-episode-steps 40" in manifest["commands"]["ship"]
    for task, measured in per_task.items():
        summary = read_json_object(results / "MT10-ddim-2" / task / "summary.json")
        assert summary["task"] == task and summary["modes"]["baseline"]["episodes"] == measured["episodes"] == 1
        assert summary["max_episode_steps"] == 40
        lines = [json.loads(x) for x in (results / "MT10-ddim-2" / task / "episodes.jsonl").read_text().splitlines()]
        assert all(line["env_steps"] <= 40 for line in lines)
        assert measured["success_once"] == summary["modes"]["baseline"]["success_rate"]
    mean = sum(m["success_once"] for m in per_task.values()) / 10
    assert manifest["baseline"]["success_once"] == pytest.approx(mean)
    assert set(manifest["demonstration_source"]) == set(MT10)
    assert "mean over 10 tasks" in capsys.readouterr().out
