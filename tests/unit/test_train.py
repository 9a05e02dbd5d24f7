"""Training without a simulator: resuming only what can be resumed, and bit for bit."""

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from fasa.errors import UsageError
from fasa.policies.checkpoint import WEIGHTS_FILE
from fasa.policies.diffusion_policy import DiffusionPolicy
from fasa.train import STATE_FILE, TrainArgs, _check_resumable, train


def write_args(run: Path, args: TrainArgs, drop: tuple[str, ...] = ()) -> None:
    run.mkdir(parents=True, exist_ok=True)
    values = {k: v for k, v in args.to_json().items() if k not in drop}
    (run / "args.json").write_text(json.dumps(values))


def test_a_run_resumes_longer_but_not_with_other_settings(tmp_path):
    first = TrainArgs(obs_mode="rgb", vision_feature_dim=64, iterations=100)
    write_args(tmp_path, first)
    _check_resumable(tmp_path, TrainArgs(obs_mode="rgb", vision_feature_dim=64, iterations=500, threads=2))
    other = TrainArgs(obs_mode="rgb", vision_feature_dim=64, encoder_keypoints=32, from_state_policy=Path("ck/P"))
    with pytest.raises(
        UsageError, match=r"other settings \(encoder_keypoints 0 -> 32; from_state_policy None -> 'ck/P'\)"
    ):
        _check_resumable(tmp_path, other)


def test_settings_older_runs_lacked_count_as_their_defaults(tmp_path):
    write_args(tmp_path, TrainArgs(obs_mode="rgb"), drop=("encoder_keypoints", "from_state_policy"))
    _check_resumable(tmp_path, TrainArgs(obs_mode="rgb"))
    with pytest.raises(UsageError, match="encoder_keypoints 0 -> 8"):
        _check_resumable(tmp_path, TrainArgs(obs_mode="rgb", encoder_keypoints=8))


def test_a_run_from_before_the_recipe_option_resumes_as_the_first_recipe_it_was(tmp_path):
    switches = ("recipe", "action_norm", "obs_norm", "grad_clip", "adam_betas", "ema", "step_embed_dim")
    write_args(tmp_path, TrainArgs(recipe="first", iterations=100), drop=switches)  # as last month's args.json
    _check_resumable(tmp_path, TrainArgs(recipe="first", iterations=500))
    with pytest.raises(UsageError, match=r"action_norm 'none' -> 'minmax'.*resume it with --recipe first"):
        _check_resumable(tmp_path, TrainArgs(iterations=500))  # today's default recipe would mix two recipes


def test_the_default_recipe_is_lerobots_and_a_switch_given_overrides_it():
    assert TrainArgs().recipe == "lerobot" and TrainArgs().batch_size == 64 and TrainArgs().ema is False
    mixed = TrainArgs(recipe="first", action_norm="minmax", batch_size=32)
    assert (mixed.action_norm, mixed.obs_norm, mixed.batch_size, mixed.ema) == ("minmax", "zscore", 32, True)
    assert mixed.recipe_record()["recipe"] == "first" and mixed.adam_betas == (0.9, 0.999)
    with pytest.raises(UsageError, match=r"recipe must be one of \('first', 'lerobot'\), got self.recipe='chi'"):
        TrainArgs(recipe="chi")


# -- training on synthetic demonstrations (no simulator) ----------------------------------------
TASK, SIDE = "Fake-v1", 16


def write_demos(root: Path, episodes: int = 3, length: int = 20, seed: int = 0) -> Path:
    """Demonstrations in the layout `fasa data` writes: a state set (the flat simulator state)
    and its rgb16 set (proprio, tool pose and goal, camera frames) of the same episodes."""
    rng = np.random.default_rng(seed)

    def walk(width: int) -> np.ndarray:
        return rng.normal(size=width) + np.cumsum(rng.normal(scale=0.1, size=(length + 1, width)), axis=0)

    data = []
    for _ in range(episodes):
        qpos, qvel, tcp, cube, goal = walk(9), rng.normal(size=(length + 1, 9)), walk(3), walk(3), walk(2)
        data.append(
            {
                "state": np.concatenate([qpos, qvel, tcp, cube, goal, cube - tcp], axis=1).astype(np.float32),
                "obs/agent/qpos": qpos.astype(np.float32),
                "obs/agent/qvel": qvel.astype(np.float32),
                "obs/extra/goal_pos": goal.astype(np.float32),
                "obs/extra/tcp_pose": tcp.astype(np.float32),
                "obs/sensor_data/base_camera/rgb": rng.integers(0, 256, (length + 1, SIDE, SIDE, 3), dtype=np.uint8),
                "actions": np.clip(rng.normal(scale=0.5, size=(length, 4)), -1, 1).astype(np.float32),
            }
        )
    for folder, keys in ((root / TASK, ("state",)), (root / TASK / f"rgb{SIDE}", ("obs/",))):
        folder.mkdir(parents=True, exist_ok=True)
        with h5py.File(folder / "demos.h5", "w") as file:
            for index, episode in enumerate(data):
                group = file.create_group(f"traj_{index}")
                group["actions"] = episode["actions"]
                for key, value in episode.items():
                    if key.startswith(keys):
                        group["obs" if key == "state" else key] = value
        episodes_json = {"episodes": [{"episode_id": i, "success": True} for i in range(len(data))]}
        (folder / "demos.json").write_text(json.dumps(episodes_json))
        (folder / "meta.json").write_text(json.dumps({"file": "demos.h5", "converted": len(data)}))
    return root


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_demos(tmp_path_factory.mktemp("demos"))


def tiny(demos: Path, out: Path, **overrides) -> TrainArgs:
    settings = dict(task=TASK, demos=demos, out=out, batch_size=6, down_dims=(8, 16, 32), warmup=2, iterations=6)
    return TrainArgs(**settings | overrides)


RGB = dict(obs_mode="rgb", image_size=SIDE, vision_feature_dim=8, random_shift=2)
SMALL_DIT = dict(dit_width=16, dit_depth=1, dit_heads=2)


def saved_tensors(run: Path) -> dict:
    return load_file(str(run / STATE_FILE)) | {
        f"policy.{k}": v for k, v in load_file(str(run / "policy" / WEIGHTS_FILE)).items()
    }


@pytest.mark.slow
@pytest.mark.parametrize("variant", [{}, RGB, {"policy_class": "flow", **SMALL_DIT}], ids=["state", "rgb", "flow"])
@pytest.mark.parametrize("stop", ["killed", "shorter run"])
def test_a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one(demos, tmp_path, variant, stop):
    # a run of its own length: a shorter run's cosine would differ, unless the warm-up covers all steps
    settings = {**variant, "checkpoint_every": 2} | ({"warmup": 6} if stop == "shorter run" else {})
    whole = train(tiny(demos, tmp_path / "whole", **settings))
    if stop == "killed":
        assert train(tiny(demos, tmp_path / "resumed", **settings), stop_after=3) is None
    else:
        train(tiny(demos, tmp_path / "resumed", **settings | {"iterations": 3}))
    assert not (tmp_path / "resumed" / "policy").exists() or stop == "shorter run"
    resumed = train(tiny(demos, tmp_path / "resumed", **settings))
    assert whole is not None and resumed is not None
    expected, got = saved_tensors(whole.parent), saved_tensors(resumed.parent)
    assert expected.keys() == got.keys() and any(k.startswith("opt.") for k in got) and "numpy_rng" in got
    differ = [key for key in expected if not torch.equal(expected[key], got[key])]
    assert not differ, f"{len(differ)} of {len(expected)} tensors differ, e.g. {differ[:3]}"


def test_a_run_killed_between_state_saves_logs_each_step_once(demos, tmp_path, monkeypatch):
    """Steps logged after the last state save are trained again on resume; the log keeps one line per step."""
    from fasa.policies.diffusion_policy import training

    monkeypatch.setattr(training, "LOG_EVERY", 1)
    run = tmp_path / "run"
    settings = {"checkpoint_every": 4}
    assert train(tiny(demos, run, **settings), stop_after=5) is None  # state saved at 4 and at the stop (5)
    log = run / "train_log.jsonl"
    # as a kill after step 6's line but before a save: the log ran ahead of the state
    log.write_text(log.read_text() + json.dumps({"step": 6, "loss": 9.0}) + "\n")
    train(tiny(demos, run, **settings))
    steps = [json.loads(line)["step"] for line in log.read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert json.loads(log.read_text().splitlines()[-1])["loss"] != 9.0  # step 6 as trained, not the stale line


def test_keep_log_until_drops_only_the_lines_after_the_step(tmp_path):
    from fasa.policies.diffusion_policy.training import keep_log_until

    log = tmp_path / "train_log.jsonl"
    log.write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (50, 100, 150, 200)))
    keep_log_until(log, 100)
    assert [json.loads(x)["step"] for x in log.read_text().splitlines()] == [50, 100]
    keep_log_until(log, 0)  # a fresh start: nothing survives
    assert log.read_text() == ""
    keep_log_until(tmp_path / "absent.jsonl", 0)  # no log yet: nothing to do
    log.write_text(json.dumps({"step": 50, "loss": 1.0}) + "\n" + '{"step": 100, "lo')  # killed mid-line
    keep_log_until(log, 100)
    assert log.read_text() == json.dumps({"step": 50, "loss": 1.0}) + "\n"


@pytest.mark.slow
def test_every_variant_trains_and_exports(demos, tmp_path):
    state = DiffusionPolicy.load(train(tiny(demos, tmp_path / "state", iterations=2)))
    assert state.extra["training"]["obs_mode"] == "state" and state.config.obs_dim == 29
    plain = DiffusionPolicy.load(train(tiny(demos, tmp_path / "plain", iterations=2, privileged_weight=0.0, **RGB)))
    assert plain.config.privileged_dim == 0 and plain.extra["training"]["privileged_weight"] == 0.0
    head = DiffusionPolicy.load(train(tiny(demos, tmp_path / "head", iterations=2, encoder_keypoints=4, **RGB)))
    assert head.config.privileged_dim == 29 - 18 and head.config.encoder_keypoints == 4
    exported = train(
        tiny(demos, tmp_path / "complete", iterations=2, from_state_policy=tmp_path / "state/policy", **RGB)
    )
    completing = DiffusionPolicy.load(exported)
    # the cube (3 dims) comes from the camera, the tool-to-cube vector (3 dims) follows from it
    assert completing.config.estimated_dims == 3 and completing.config.derived_dims == 3
    for name, tensor in state.denoiser.state_dict().items():
        torch.testing.assert_close(completing.denoiser.state_dict()[name], tensor)  # frozen
    assert completing.extra["training"]["state_policy"] == str(tmp_path / "state/policy")
    rgb = {"state": np.zeros((2, 23), np.float32), "rgb": np.zeros((2, SIDE, SIDE, 3), np.uint8)}
    for policy in (plain, head, completing):
        assert policy.generate(policy.encode(rgb), 2).shape == (8, 4)


def test_train_args_name_the_bad_value():
    with pytest.raises(UsageError, match=r"self.iterations=0"):
        TrainArgs(iterations=0)
    with pytest.raises(UsageError, match=r"self.warmup=-1"):
        TrainArgs(warmup=-1)
    with pytest.raises(UsageError, match=r"self.obs_mode='depth'"):
        TrainArgs(obs_mode="depth")
    with pytest.raises(UsageError, match=r"self.threads=0"):
        TrainArgs(threads=0)


# -- the policy classes ---------------------------------------------------------------------------
def test_a_policy_class_is_a_preset_of_config_fields_each_overridable():
    assert TrainArgs(recipe="first").policy_fields() == {}  # a first-recipe U-Net's config is as it has always been
    assert TrainArgs().policy_fields() == {  # the default recipe, LeRobot's, records its three config fields
        "action_normalization": "minmax",
        "observation_normalization": "minmax",
        "diffusion_step_embed_dim": 128,
    }
    dit = TrainArgs(policy_class="dit", recipe="first").policy_fields()
    assert dit == {
        "denoiser": "dit",
        "objective": "ddpm",
        "prediction_type": "sample",
        "beta_schedule": "squaredcos_cap_v2",
        "num_train_timesteps": 1000,
        "sampler": "dpm",
        "num_inference_steps": 5,
        "dit_width": 128,
        "dit_depth": 4,
        "dit_heads": 4,
    }
    flow = TrainArgs(policy_class="flow", base_steps=32, flow_time_alpha=1.0, dit_width=192).policy_fields()
    assert flow["objective"] == "flow" and flow["sampler"] == "euler" and flow["num_inference_steps"] == 32
    assert flow["flow_time_alpha"] == 1.0 and flow["dit_width"] == 192
    on_unet = TrainArgs(policy_class="flow", denoiser="unet1d").policy_fields()
    assert on_unet["denoiser"] == "unet1d" and "dit_width" not in on_unet
    assert TrainArgs(policy_class="dit", sampler="ddim", base_steps=10).policy_fields()["sampler"] == "ddim"
    assert TrainArgs(policy_class="flow").run_dir == Path("runs/train/PickCube-v1-flow")
    assert TrainArgs(policy_class="dit", obs_mode="rgb").run_dir == Path("runs/train/PickCube-v1-rgb64-dit")
    assert TrainArgs().run_dir == Path("runs/train/PickCube-v1")


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"policy_class": "vit"}, "self.policy_class='vit'"),
        ({"policy_class": "flow", "sampler": "dpm"}, "sampler must be one of ('euler',) for the 'flow' objective"),
        ({"policy_class": "dit", "sampler": "euler"}, "sampler must be one of ('ddpm', 'ddim', 'dpm')"),
        ({"policy_class": "dit", "base_steps": 1001}, "self.num_inference_steps=1001"),
        ({"policy_class": "flow", "prediction_type": "sample"}, "flow predicts a velocity"),
        ({"policy_class": "dit", "dit_width": 30}, "self.dit_width=30, self.dit_heads=4"),
        ({"denoiser": "mlp"}, "self.denoiser='mlp'"),
    ],
)
def test_a_class_setting_that_cannot_work_is_a_usage_error(options, message):
    with pytest.raises(UsageError, match=re.escape(message)):
        TrainArgs(**options)


@pytest.mark.parametrize("policy_class", ["dit", "flow"])
def test_the_new_classes_train_and_export_what_they_are(demos, tmp_path, policy_class):
    from fasa.policies.diffusion_policy.dit import DiT

    policy = DiffusionPolicy.load(train(tiny(demos, tmp_path / policy_class, policy_class=policy_class, **SMALL_DIT)))
    assert isinstance(policy.denoiser, DiT) and policy.extra["training"]["policy_class"] == policy_class
    assert policy.config.objective == {"dit": "ddpm", "flow": "flow"}[policy_class]
    assert (policy.sampler_name, policy.base_steps) == {"dit": ("dpm", 5), "flow": ("euler", 10)}[policy_class]
    assert policy.generate(policy.encode(np.zeros((2, 29), np.float32)), policy.base_steps).shape == (8, 4)


def test_a_camera_flow_policy_completes_the_state_of_a_frozen_flow_policy(demos, tmp_path):
    from fasa.policies.diffusion_policy.dit import DiT

    flow = dict(policy_class="flow", **SMALL_DIT)
    state_run = train(tiny(demos, tmp_path / "state", iterations=2, **flow))
    with pytest.raises(UsageError, match="is a flow policy: pass --policy-class flow"):
        train(tiny(demos, tmp_path / "unet", iterations=2, from_state_policy=state_run, **RGB))
    camera = DiffusionPolicy.load(
        train(tiny(demos, tmp_path / "rgb", iterations=2, from_state_policy=state_run, **RGB, **flow))
    )
    state = DiffusionPolicy.load(state_run)
    assert isinstance(camera.denoiser, DiT) and camera.config.objective == "flow"
    assert (camera.sampler_name, camera.base_steps) == ("euler", 10) and camera.extra["training"][
        "policy_class"
    ] == "flow"
    for name, tensor in state.denoiser.state_dict().items():
        torch.testing.assert_close(camera.denoiser.state_dict()[name], tensor)  # frozen, flow's velocity net
    rgb = {"state": np.zeros((2, 23), np.float32), "rgb": np.zeros((2, SIDE, SIDE, 3), np.uint8)}
    assert camera.generate(camera.encode(rgb), 3).shape == (8, 4)


# -- the recipe factors (#23): LeRobot's choices, each a switch ---------------------------------
LEROBOT_RECIPE = dict(
    action_norm="minmax", obs_norm="minmax", grad_clip=10.0, adam_betas=(0.95, 0.999), ema=False, step_embed_dim=128
)


def test_lerobots_recipe_trains_a_policy_whose_actions_come_back_in_the_demonstrations_range(demos, tmp_path):
    policy = DiffusionPolicy.load(train(tiny(demos, tmp_path / "lerobot", **LEROBOT_RECIPE)))
    config, record = policy.config, policy.extra["training"]["recipe"]
    assert config.action_normalization == "minmax" and config.observation_normalization == "minmax"
    assert config.diffusion_step_embed_dim == 128
    assert record["ema"] is False and record["grad_clip"] == 10.0 and record["adam_betas"] == [0.95, 0.999]
    from fasa.data.demos import load_demos

    observations, actions = load_demos(demos / TASK)[:2]
    low, high = np.concatenate(actions).min(0), np.concatenate(actions).max(0)
    # the stored map takes each dim's [min, max] to [-1, 1] (fp16 weights: within a few ulps)
    scale = policy.action_normalizer
    np.testing.assert_allclose(scale.denormalize(torch.tensor([-1.0, 1.0])[:, None]).numpy(), [low, high], atol=2e-3)
    states = np.concatenate(observations)
    normalized = policy.normalizer.normalize_array(states)
    assert normalized.min() >= -1.01 and normalized.max() <= 1.01 and np.abs(normalized).max() > 0.99
    chunk = policy.generate(policy.encode(observations[0][:2]), 3, torch.Generator().manual_seed(0))
    # clip_sample bounds the normalized chunk to [-1, 1]: in raw units, the demonstrations' range
    assert (chunk >= low - 2e-3).all() and (chunk <= high + 2e-3).all()
    assert not np.allclose(chunk, np.clip(chunk, -0.05, 0.05))  # a raw [-1, 1] clip would not undo a scaling


def test_without_ema_the_export_is_the_last_steps_weights(demos, tmp_path):
    exported = train(tiny(demos, tmp_path / "last", ema=False, iterations=3))
    state = load_file(str(tmp_path / "last" / STATE_FILE))
    policy = load_file(str(exported / WEIGHTS_FILE))
    for key, value in policy.items():
        if key in ("obs_mean", "obs_std"):
            continue
        torch.testing.assert_close(value.float(), state[f"model.{key}"].half().float())


@pytest.mark.slow
def test_gradient_clipping_changes_the_weights_and_a_default_run_is_unchanged_by_the_new_switches(demos, tmp_path):
    plain = saved_tensors(train(tiny(demos, tmp_path / "plain", iterations=3, recipe="first")).parent)
    explicit = saved_tensors(
        train(
            tiny(
                demos,
                tmp_path / "explicit",
                iterations=3,
                action_norm="none",
                obs_norm="zscore",
                grad_clip=0.0,
                adam_betas=(0.9, 0.999),
                ema=True,
                step_embed_dim=64,
            )
        ).parent
    )
    assert all(torch.equal(plain[k], explicit[k]) for k in plain)  # --recipe first is the first recipe, bit for bit
    clipped = saved_tensors(
        train(tiny(demos, tmp_path / "clipped", iterations=3, recipe="first", grad_clip=1e-3)).parent
    )
    assert not torch.equal(plain["model.unet.final.1.weight"], clipped["model.unet.final.1.weight"])


def test_a_first_recipe_config_is_saved_as_before_and_bad_recipe_values_are_named():
    from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig

    plain = DiffusionPolicyConfig(obs_dim=29, act_dim=4)
    assert "action_normalization" not in plain.to_dict() and "observation_normalization" not in plain.to_dict()
    scaled = DiffusionPolicyConfig(obs_dim=29, act_dim=4, action_normalization="minmax")
    assert DiffusionPolicyConfig.from_dict(scaled.to_dict()) == scaled
    with pytest.raises(ValueError, match="action_normalization must be one of"):
        DiffusionPolicyConfig(obs_dim=29, act_dim=4, action_normalization="zscore")
    with pytest.raises(UsageError, match=r"self.action_norm='max'"):
        TrainArgs(action_norm="max")
    with pytest.raises(UsageError, match=r"self.adam_betas=\(0.9, 1.0\)"):
        TrainArgs(adam_betas=(0.9, 1.0))
