"""The real pieces, small: ManiSkill3 demonstrations, training, evaluation in the simulator."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from fasa.data.demos import generate_demos, load_demos
from fasa.errors import UsageError
from fasa.eval.evaluate import EvalArgs, evaluate
from fasa.eval.results import EPISODES_FILE, SUMMARY_FILE
from fasa.policies.diffusion_policy import DiffusionPolicy
from fasa.train import STATE_FILE, TrainArgs, train

pytestmark = pytest.mark.sim
TASK = "PickCube-v1"


@pytest.fixture(scope="module")
def demos(tmp_path_factory, maniskill):
    root = tmp_path_factory.mktemp("demos")
    generate_demos(TASK, num_demos=2, root=root)
    return root


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory, demos):
    run = tmp_path_factory.mktemp("train")
    args = dict(task=TASK, demos=demos, out=run, batch_size=8, down_dims=(16, 32, 64), checkpoint_every=2, warmup=1)
    train(TrainArgs(iterations=2, **args))
    first = (run / STATE_FILE).stat().st_mtime_ns
    exported = train(TrainArgs(iterations=4, **args))  # resumes at step 2
    assert (run / STATE_FILE).stat().st_mtime_ns > first
    assert json.loads((run / "args.json").read_text())["iterations"] == 4
    return exported


def test_demos_are_generated_converted_and_reused(demos, capsys):
    observations, actions, meta = load_demos(demos / TASK)
    assert meta["converted"] == len(observations) == 2
    assert meta["planning_failures"] >= 0 and meta["conversion_failures"] == 0
    for obs, act in zip(observations, actions, strict=True):
        assert obs.shape == (len(act) + 1, 42) and act.shape[1] == 4
        assert np.all(np.abs(act) <= 1.0 + 1e-6)
    generate_demos(TASK, num_demos=2, root=demos)
    assert "reusing" in capsys.readouterr().out
    with pytest.raises(UsageError, match="holds demonstrations made with"):
        generate_demos(TASK, num_demos=3, root=demos)
    assert not any(p.name.endswith(".partial") for p in demos.iterdir())


def test_trained_policy_loads_and_samples(tiny_policy):
    policy = DiffusionPolicy.load(tiny_policy)
    stats = policy.extra["fasa_stats"]
    assert stats["motion_std"] > 0 and stats["requests"] > 0
    assert policy.extra["training"]["iterations"] == 4
    encoding = policy.encode(np.zeros((2, 42), dtype=np.float32))
    for steps in (1, 4, 100):
        assert policy.generate(encoding, steps).shape == (8, 4)


def test_eval_harness_runs_resumes_and_summarizes(tiny_policy, tmp_path):
    out = tmp_path / "eval"
    args = EvalArgs(
        task=TASK,
        modes=("baseline", "fasa", "static-match"),
        episodes=2,
        sampler="ddim",
        base_steps=3,
        policy=tiny_policy,
        out=out,
    )
    summary = evaluate(args)
    lines = [json.loads(x) for x in (out / EPISODES_FILE).read_text().splitlines()]
    assert sorted((x["mode"], x["episode"]) for x in lines) == sorted(
        (m, i) for m in ("baseline", "fasa", "static-match") for i in range(2)
    )
    assert {x["seed"] for x in lines} == {1000, 1001}
    for key in ("task", "policy", "sampler", "base_steps", "episodes", "seed", "modes"):
        assert key in summary
    assert summary["sampler"] == "ddim" and summary["base_steps"] == 3
    for mode in ("baseline", "fasa", "static-match"):
        m = summary["modes"][mode]
        for key in (
            "success_rate",
            "success_ci95",
            "mean_steps",
            "latency_ms",
            "controller_us",
            "speedup",
            "step_ratio",
            "requests",
        ):
            assert key in m
        assert set(m["latency_ms"]) == {"mean", "median", "p95"}
    assert summary["modes"]["baseline"]["mean_steps"] == 3.0
    base_lines = [x for x in lines if x["mode"] == "baseline"]
    assert all(len(x["steps"]) == len(x["latency_ms"]) > 0 for x in base_lines)

    # A kill after three episodes, one line torn: the rerun redoes only what is missing.
    kept = (out / EPISODES_FILE).read_text().splitlines()[:3]
    (out / EPISODES_FILE).write_text("\n".join(kept) + '\n{"mode": "fa')
    (out / SUMMARY_FILE).unlink()
    # The run was measured on the engine auto picked here (the default), by name: resuming it eagerly would mix
    # latencies.
    from fasa.eval.default_engine import measured_fastest

    fastest = measured_fastest(tiny_policy, "ddim", 3)
    assert json.loads((out / "run.json").read_text())["engine"] == summary["engine"] == fastest != "auto"
    with pytest.raises(UsageError, match="mix latencies"):
        evaluate(dataclasses.replace(args, trace=False))
    again = evaluate(args)
    resumes = json.loads((out / "run.json").read_text())["resumes"]
    assert len(resumes) == 1 and {"git_commit", "fasa_version", "machine"} <= set(resumes[0])
    rerun = [json.loads(x) for x in (out / EPISODES_FILE).read_text().splitlines()]
    assert len(rerun) == 6 and rerun[:3] == [json.loads(x) for x in kept]
    assert again["modes"]["baseline"]["success_rate"] == summary["modes"]["baseline"]["success_rate"]
    # Paired noise: a rerun episode takes the same actions, so it gets the same steps.
    assert [x["steps"] for x in rerun if x["mode"] == "baseline"] == [x["steps"] for x in base_lines]

    # A finished folder is returned, never overwritten; a different request is refused.
    assert evaluate(args)["modes"].keys() == again["modes"].keys()
    with pytest.raises(UsageError, match="different evaluation"):
        evaluate(
            EvalArgs(
                task=TASK, modes=("baseline",), episodes=2, sampler="ddim", base_steps=3, policy=tiny_policy, out=out
            )
        )


def test_ship_writes_manifest_with_baseline_success(tiny_policy, tmp_path):
    import shutil

    from fasa.ship import ShipArgs, ship

    run = tmp_path / "run"  # a copy of the tiny run, whose 4 iterations logged no line: give it one to ship
    shutil.copytree(tiny_policy.parent, run)
    (run / "train_log.jsonl").write_text(json.dumps({"step": 4, "loss": 0.5}) + "\n")
    target = ship(ShipArgs(task=TASK, run=run, dest=tmp_path / "ck", episodes=1, results=tmp_path / "results"))
    manifest = json.loads((target / "manifest.json").read_text())
    assert manifest["baseline"]["episodes"] == 1 and manifest["baseline"]["steps"] == 100
    assert manifest["iterations"] == 4 and manifest["demonstrations"] == 2
    assert "fasa train --task PickCube-v1" in manifest["commands"]["train"]
    assert DiffusionPolicy.load(target).config.obs_dim == 42
    # the loss curve ships beside the baseline: the run's own log, line for line
    log = Path(manifest["training_log"])
    assert log.parent == tmp_path / "results" / f"{target.name}-train"
    assert log.read_text() == (run / "train_log.jsonl").read_text() != ""
    assert json.loads((log.parent / "args.json").read_text())["iterations"] == 4


# -- visuomotor: the camera rendered on the CPU (lavapipe), an RGB policy in the loop -----------
RGB_SIDE = 32  # small frames keep the test quick; the shipped policy uses 64


def test_the_camera_renders_real_frames(maniskill):
    from fasa.envs.maniskill import make_env, split_rgb_obs

    env = make_env(TASK, obs_mode="rgb", image_size=64)
    frames = []
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        state, image = split_rgb_obs(obs)
        frames.append(image[0])
    env.close()
    assert state.shape == (1, 29) and frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 10  # a scene, not a blank buffer
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).mean() > 0.5  # the cube moved with the seed


@pytest.fixture(scope="module")
def rgb_policy(tmp_path_factory, demos):
    from fasa.data.demos import generate_rgb_demos

    generate_rgb_demos(TASK, root=demos, image_size=RGB_SIDE)
    run = tmp_path_factory.mktemp("train_rgb")
    return train(
        TrainArgs(
            task=TASK,
            demos=demos,
            out=run,
            obs_mode="rgb",
            image_size=RGB_SIDE,
            random_shift=2,
            iterations=2,
            batch_size=4,
            down_dims=(16, 32, 64),
            warmup=1,
        )
    )


def test_rgb_demos_match_the_state_demos(demos, rgb_policy):
    from fasa.data.demos import load_privileged_states, load_rgb_demos, rgb_demo_dir

    states, frames, actions, meta = load_rgb_demos(rgb_demo_dir(demos, TASK, RGB_SIDE))
    _, state_actions, _ = load_demos(demos / TASK)
    privileged = load_privileged_states(rgb_demo_dir(demos, TASK, RGB_SIDE), demos / TASK)
    assert meta["converted"] == len(frames) == 2
    for state, image, act, reference, full in zip(states, frames, actions, state_actions, privileged, strict=True):
        assert state.shape == (len(act) + 1, 29) and image.shape == (len(act) + 1, RGB_SIDE, RGB_SIDE, 3)
        np.testing.assert_allclose(act, reference, atol=1e-6)  # the same plans, converted the same way
        assert image[0].std() > 5 and np.abs(image[-1].astype(int) - image[0].astype(int)).mean() > 1
        # the state replay is the same episode step for step: its joints are the rgb set's joints
        assert full.shape == (len(act) + 1, 42)
        np.testing.assert_allclose(full[:, :18], state[:, :18], atol=1e-5)


def test_the_env_renders_what_the_rgb_demos_recorded(demos, rgb_policy):
    """What the policy sees in evaluation is what it was trained on: the same seed and actions
    give the recorded frames and states, through make_env and split_rgb_obs."""
    import torch

    from fasa.data.demos import load_rgb_demos, rgb_demo_dir
    from fasa.envs.maniskill import make_env, split_rgb_obs

    folder = rgb_demo_dir(demos, TASK, RGB_SIDE)
    states, frames, actions, meta = load_rgb_demos(folder)
    seed = json.loads((folder / meta["file"]).with_suffix(".json").read_text())["episodes"][0]["reset_kwargs"]["seed"]
    env = make_env(TASK, obs_mode="rgb", image_size=RGB_SIDE)
    obs, _ = env.reset(seed=seed)
    for t in range(len(actions[0]) + 1):
        state, image = split_rgb_obs(obs)
        np.testing.assert_array_equal(image[0], frames[0][t])
        np.testing.assert_allclose(state[0], states[0][t], atol=1e-5)
        if t < len(actions[0]):
            obs, *_ = env.step(torch.from_numpy(actions[0][t])[None])
    env.close()


def test_rgb_policy_runs_an_episode_with_fasa(rgb_policy, tmp_path):
    policy = DiffusionPolicy.load(rgb_policy)
    assert policy.config.image_size == RGB_SIDE and policy.extra["training"]["obs_mode"] == "rgb"
    assert policy.config.privileged_dim == 42 - 18  # trained with the auxiliary head on the world state
    summary = evaluate(
        EvalArgs(task=TASK, modes=("fasa",), episodes=1, sampler="ddim", base_steps=4, policy=rgb_policy, out=tmp_path)
    )
    line = json.loads((tmp_path / EPISODES_FILE).read_text().splitlines()[0])
    fasa = summary["modes"]["fasa"]
    assert fasa["requests"] == len(line["steps"]) > 1
    # the encoder runs inside each request's measured latency, once
    assert 0 < fasa["encode_ms"] < fasa["latency_ms"]["median"] and len(line["encode_ms"]) == len(line["steps"])
    # the vision term reads the encoder's feature: it changes between requests as the scene does
    assert all(v is not None for v in line["delta_vision"][1:]) and len(set(line["delta_vision"][1:])) > 1


def test_ship_keeps_an_rgb_policy_apart_from_the_state_one(rgb_policy, tmp_path):
    from fasa.ship import ShipArgs, ship

    args = dict(task=TASK, run=rgb_policy.parent, dest=tmp_path / "ck", episodes=1, results=tmp_path / "results")
    with pytest.raises(UsageError, match="rgb policy"):
        ship(ShipArgs(**args))  # shipped as a state policy: refused
    target = ship(ShipArgs(obs_mode="rgb", image_size=RGB_SIDE, **args))
    assert target.name == f"{TASK}-rgb{RGB_SIDE}"
    manifest = json.loads((target / "manifest.json").read_text())
    assert manifest["name"] == target.name and manifest["task"] == TASK
    assert f"--obs-mode rgb --image-size {RGB_SIDE}" in manifest["commands"]["train"]
    assert "--random-shift 2" in manifest["commands"]["train"]
    assert "--privileged-weight 1.0" in manifest["commands"]["train"]
    assert "--obs-mode rgb" in manifest["commands"]["data"] and manifest["demonstration_source"]["converted"] == 2
    assert manifest["demonstration_source"]["wall_time_s"] > 0  # the data's cost travels with the checkpoint
    assert (tmp_path / "results" / f"{target.name}-ddpm-100" / "summary.json").exists()


def test_an_rgb_policy_builds_on_the_state_policy(demos, tiny_policy, rgb_policy, tmp_path):
    """`--from-state-policy`: the camera fills the state dims the rgb observation lacks, and the
    state policy's frozen denoiser acts on the completed state in the real simulator."""
    import torch

    state_policy = DiffusionPolicy.load(tiny_policy)
    exported = train(
        TrainArgs(
            task=TASK,
            demos=demos,
            out=tmp_path / "run",
            obs_mode="rgb",
            image_size=RGB_SIDE,
            from_state_policy=tiny_policy,
            iterations=3,
            batch_size=4,
            warmup=1,
        )
    )
    policy = DiffusionPolicy.load(exported)
    completion = policy.config.state_completion
    # the 13 dims the rgb state lacks (the cube's pose and two vectors that involve it) come from
    # the camera or follow from it (with 100 demonstrations 7 and 6; two may not confirm the fit)
    assert len(completion) == 42 and completion[:18] == tuple(range(18))
    assert set(completion[29:]) <= {-1, -2} and -1 not in completion[:29] and completion[29:36] == (-1,) * 7
    # given the true camera-only dims, the completed state is the state policy's normalized state
    from fasa.data.demos import load_privileged_states, load_rgb_demos, rgb_demo_dir

    states, _, _, _ = load_rgb_demos(rgb_demo_dir(demos, TASK, RGB_SIDE))
    full = torch.from_numpy(np.concatenate(load_privileged_states(rgb_demo_dir(demos, TASK, RGB_SIDE), demos / TASK)))
    rgb = torch.from_numpy(np.concatenate(states))
    parts = policy.completion
    target = parts.target(full)
    derived = (
        torch.cat([policy.normalizer(rgb), target[:, parts.estimated_at]], dim=-1) @ parts.derived_weight.T
        + parts.derived_bias
    )
    torch.testing.assert_close(derived, target[:, parts.derived_at], atol=2e-3, rtol=0)
    copied = parts.target(rgb[:, parts.copy_from], parts.copied_at)
    torch.testing.assert_close(copied, target[:, parts.copied_at])
    for name, tensor in state_policy.denoiser.state_dict().items():
        torch.testing.assert_close(policy.denoiser.state_dict()[name], tensor)  # the denoiser stayed frozen
    assert policy.extra["training"]["state_policy"] == str(tiny_policy)
    out = tmp_path / "eval"
    summary = evaluate(
        EvalArgs(task=TASK, modes=("fasa",), episodes=1, sampler="ddim", base_steps=4, policy=exported, out=out)
    )
    line = json.loads((out / EPISODES_FILE).read_text().splitlines()[0])
    assert summary["modes"]["fasa"]["requests"] == len(line["steps"]) > 1
    assert len(set(line["delta_vision"][1:])) > 1
    with pytest.raises(UsageError, match="not a state policy"):
        rgb_args = TrainArgs(task=TASK, demos=demos, obs_mode="rgb", image_size=RGB_SIDE, out=tmp_path / "bad")
        train(dataclasses.replace(rgb_args, from_state_policy=exported))


@pytest.mark.parametrize(("policy_class", "sampler", "steps"), [("dit", "dpm", 5), ("flow", "euler", 10)])
def test_a_new_class_trains_and_runs_fasa_from_the_command_line(demos, tmp_path, policy_class, sampler, steps):
    """`fasa train --policy-class CLASS` then `fasa eval --policy RUN/policy`, at the class's own sampler and K."""
    from fasa.cli import main
    from fasa.policies.diffusion_policy.dit import DiT

    run = tmp_path / "run"
    small = ["--dit-width", "32", "--dit-depth", "2", "--batch-size", "8", "--warmup", "1", "--threads", "1"]
    main(
        ["train", "--task", TASK, "--demos", str(demos), "--out", str(run), "--policy-class", policy_class]
        + ["--iterations", "3", *small]
    )
    policy = DiffusionPolicy.load(run / "policy")
    assert isinstance(policy.denoiser, DiT) and policy.extra["training"]["policy_class"] == policy_class
    out = tmp_path / "eval"
    main(
        ["eval", "--task", TASK, "--policy", str(run / "policy"), "--modes", "baseline", "fasa"]
        + ["--episodes", "1", "--out", str(out)]
    )
    summary = json.loads((out / SUMMARY_FILE).read_text())
    from fasa.eval.default_engine import measured_fastest

    fastest = measured_fastest(run / "policy", sampler, steps)  # the default engine: the fastest here, by name
    assert (summary["sampler"], summary["base_steps"], summary["engine"]) == (sampler, steps, fastest)
    assert summary["modes"]["baseline"]["mean_steps"] == steps and summary["modes"]["fasa"]["requests"] > 0

    # shipped with a baseline measured at the class's own sampler and K, under its own name
    from fasa.ship import ShipArgs, ship

    target = ship(
        ShipArgs(
            task=TASK, policy_class=policy_class, run=run, dest=tmp_path / "ck", episodes=1, results=tmp_path / "res"
        )
    )
    manifest = json.loads((target / "manifest.json").read_text())
    assert target.name == f"{TASK}-{policy_class}" and manifest["name"] == target.name
    assert (manifest["baseline"]["sampler"], manifest["baseline"]["steps"]) == (sampler, steps)
    assert f"--policy-class {policy_class}" in manifest["commands"]["train"] and "DiT (2 blocks" in manifest["policy"]
    assert f"--sampler {sampler} --base-steps {steps}" in manifest["commands"]["baseline_eval"]
    with pytest.raises(UsageError, match=f"is a {policy_class} policy, not unet"):
        ship(ShipArgs(task=TASK, run=run, dest=tmp_path / "ck2", episodes=1, results=tmp_path / "res"))
