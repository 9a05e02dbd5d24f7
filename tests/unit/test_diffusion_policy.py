import json

import numpy as np
import pytest
import torch

from fasa import FASAConfig, FASAPolicy, FASARuntime
from fasa.policies.checkpoint import CheckpointError
from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig

OBS_DIM, ACT_DIM = 30, 4


def small_policy(seed=0):
    torch.manual_seed(seed)
    config = DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, down_dims=(16, 32, 64), num_inference_steps=10)
    mean, std = np.linspace(-1, 1, OBS_DIM), np.linspace(0.5, 2, OBS_DIM)
    return DiffusionPolicy(config, obs_mean=mean, obs_std=std).eval()


def observation(seed=0):
    return np.random.default_rng(seed).normal(size=(2, OBS_DIM)).astype(np.float32)


def test_implements_the_runtime_protocol():
    assert isinstance(small_policy(), FASAPolicy)


def test_encode_splits_proprio_and_world_from_one_forward():
    policy = small_policy()
    obs = observation()
    encoding = policy.encode(obs)
    normalized = (obs - policy.normalizer.mean.numpy()) / policy.normalizer.std.numpy()
    assert encoding.condition.shape == (1, 2 * OBS_DIM)
    np.testing.assert_allclose(encoding.qpos, normalized[-1, :9], rtol=1e-6)
    np.testing.assert_allclose(encoding.qvel, normalized[-1, 9:18], rtol=1e-6)
    np.testing.assert_allclose(encoding.vision, normalized[-1, 18:], rtol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        policy.encode(np.zeros((3, OBS_DIM)))


@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "dpm"])
def test_generates_chunks_at_any_step_count(sampler):
    policy = small_policy()
    policy.use_sampler(sampler, 10)
    encoding = policy.encode(observation())
    chunks = {n: policy.generate(encoding, n, torch.Generator().manual_seed(0)) for n in (1, 3, 10)}
    for chunk in chunks.values():
        assert chunk.shape == (8, ACT_DIM) and np.all(np.abs(chunk) <= 1.0 + 1e-5)
    if sampler != "dpm":  # an untrained net drives unclipped DPM-Solver to the clamp at any step count
        assert not np.allclose(chunks[1], chunks[10])
    again = policy.generate(encoding, 3, torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(again, chunks[3])


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_traced_unet_samples_the_same_actions(sampler):
    policy = small_policy()
    policy.use_sampler(sampler, 10)
    encoding = policy.encode(observation())
    eager = {n: policy.generate(encoding, n, torch.Generator().manual_seed(3)) for n in (1, 4, 10)}
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    assert not policy.traced and policy.trace_for_inference().traced
    assert policy.state_dict().keys() == state.keys()  # the traced copy is no submodule: saving is unchanged
    for n, chunk in eager.items():
        np.testing.assert_allclose(policy.generate(encoding, n, torch.Generator().manual_seed(3)), chunk, atol=1e-5)


def test_runtime_drives_the_policy():
    policy = small_policy()
    runtime = FASARuntime(policy, FASAConfig(base_steps=10))
    result = runtime.act(observation(), force=np.zeros(6), generator=torch.Generator().manual_seed(0))
    assert result.actions.shape == (8, ACT_DIM) and 1 <= result.decision.steps <= 10


def test_save_load_round_trip(tmp_path):
    policy = small_policy()
    policy.save(tmp_path / "ck", extra={"fasa_stats": {"motion_median": 1.0}})
    loaded = DiffusionPolicy.load(tmp_path / "ck")
    assert loaded.config == policy.config and loaded.extra["fasa_stats"]["motion_median"] == 1.0
    encoding = policy.encode(observation())
    a = policy.generate(encoding, 5, torch.Generator().manual_seed(1))
    b = loaded.generate(loaded.encode(observation()), 5, torch.Generator().manual_seed(1))
    np.testing.assert_allclose(a, b, atol=2e-2)  # fp16 storage
    assert (tmp_path / "ck" / "model.safetensors").stat().st_size < 2 * sum(
        p.numel() for p in policy.parameters()
    ) + 50_000


def test_corrupted_checkpoints_give_clear_errors(tmp_path):
    small_policy().save(tmp_path / "ck")
    weights = tmp_path / "ck" / "model.safetensors"
    data = weights.read_bytes()

    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="model.safetensors"):
        DiffusionPolicy.load(tmp_path / "ck")

    weights.write_bytes(b"\x80\x04 this is a pickle, not safetensors")
    with pytest.raises(CheckpointError, match="model.safetensors"):
        DiffusionPolicy.load(tmp_path / "ck")

    weights.write_bytes(data)
    config = tmp_path / "ck" / "config.json"
    config.write_text("{ not json")
    with pytest.raises(CheckpointError, match="config.json"):
        DiffusionPolicy.load(tmp_path / "ck")

    config.write_text(json.dumps({"policy": "something_else"}))
    with pytest.raises(CheckpointError, match="not a fasa diffusion_policy"):
        DiffusionPolicy.load(tmp_path / "ck")

    other = DiffusionPolicyConfig(obs_dim=OBS_DIM + 1, act_dim=ACT_DIM, down_dims=(16, 32, 64))
    config.write_text(json.dumps({"policy": "diffusion_policy", "config": other.to_dict()}))
    with pytest.raises(CheckpointError, match="do not match"):
        DiffusionPolicy.load(tmp_path / "ck")

    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        DiffusionPolicy.load(tmp_path / "missing")


def test_config_validation_messages():
    with pytest.raises(ValueError, match="act_horizon"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, act_horizon=16)
    with pytest.raises(ValueError, match="obs_dim"):
        DiffusionPolicyConfig(obs_dim=10, act_dim=ACT_DIM)
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, num_inference_steps=101)
    with pytest.raises(ValueError, match=r"self.kernel_size=4"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, kernel_size=4)
    with pytest.raises(ValueError, match=r"self.delta_action_dims=5"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, delta_action_dims=5)
    with pytest.raises(ValueError, match=r"self.beta_schedule='cosine'"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, beta_schedule="cosine")


def test_checkpoints_keep_the_shipped_tensor_names():
    keys = set(small_policy().state_dict())
    assert {"obs_mean", "obs_std"} <= keys and all(k.startswith("unet.") for k in keys - {"obs_mean", "obs_std"})


def test_a_new_denoiser_is_a_registry_entry(monkeypatch):
    from fasa.policies.diffusion_policy import registry

    class Zero(torch.nn.Module):  # a denoiser that always predicts no noise
        def __init__(self, config):
            super().__init__()
            self.scale = torch.nn.Parameter(torch.zeros(()))

        def forward(self, sample, timestep, condition):
            return sample * self.scale

    monkeypatch.setitem(registry.DENOISERS, "zero", Zero)
    config = DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, denoiser="zero", num_inference_steps=5)
    policy = DiffusionPolicy(config).eval()
    # only the U-Net keeps the shipped layout's unet.* names; another denoiser's weights say what they are
    assert isinstance(policy.denoiser, Zero) and set(policy.state_dict()) == {"denoiser.scale", "obs_mean", "obs_std"}
    assert policy.generate(policy.encode(observation()), 5, torch.Generator().manual_seed(0)).shape == (8, ACT_DIM)
    with pytest.raises(ValueError, match=r"unknown denoiser 'transformer'; choose one of \['dit', 'unet1d', 'zero'\]"):
        DiffusionPolicy(DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, denoiser="transformer"))


def test_an_unknown_objective_in_a_checkpoint_is_a_clear_error(tmp_path):
    small_policy().save(tmp_path / "ck")
    config = tmp_path / "ck" / "config.json"
    meta = json.loads(config.read_text())
    meta["config"]["objective"] = "consistency"
    config.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="unknown objective 'consistency'"):
        DiffusionPolicy.load(tmp_path / "ck")


def test_dpm_solver_clips_its_x0_prediction_like_ddim():
    """DPM-Solver++ has no clip_sample: dynamic thresholding with its bound fixed at 1 clips x0 to [-1, 1]."""
    import torch

    policy = small_policy()
    scheduler = policy.objective.scheduler("dpm")
    assert scheduler.config.thresholding and scheduler.config.sample_max_value == 1.0
    x0 = torch.tensor([[[3.0, -0.5, 0.25, -7.0]]])
    clipped = scheduler._threshold_sample(x0)
    torch.testing.assert_close(clipped, x0.clamp(-1.0, 1.0))


def test_a_multi_task_config_keeps_its_one_hot_out_of_the_feature():
    config = DiffusionPolicyConfig(
        obs_dim=OBS_DIM + 3, act_dim=ACT_DIM, down_dims=(16, 32, 64), task_embedding="onehot", tasks=("a", "b", "c")
    )
    assert config.task_dims == 3
    assert DiffusionPolicyConfig.from_dict(config.to_dict()) == config
    assert "tasks" not in DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM).to_dict()  # saved as before
    policy = DiffusionPolicy(config)
    encoding = policy.encode(np.zeros((config.obs_horizon, config.obs_dim), np.float32))
    assert encoding.vision.shape == (OBS_DIM - 2 * config.num_joints,)
    with pytest.raises(ValueError, match="needs its tasks"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, task_embedding="onehot")


# -- the other classes of the family: the same policy with another denoiser and objective --------------
CLASSES = {
    "dit": dict(denoiser="dit", prediction_type="sample", sampler="dpm", num_inference_steps=5),
    "flow": dict(denoiser="dit", objective="flow", sampler="euler", num_inference_steps=10),
    "flow-unet": dict(objective="flow", sampler="euler", num_inference_steps=10, down_dims=(16, 32, 64)),
}


def class_policy(name, seed=0):
    """A policy of class ``name`` with random (not zero-initialized) weights, as fp16 stores them."""
    torch.manual_seed(seed)
    fields = dict(obs_dim=OBS_DIM, act_dim=ACT_DIM, dit_width=32, dit_depth=2) | CLASSES[name]
    policy = DiffusionPolicy(DiffusionPolicyConfig(**fields), obs_mean=np.zeros(OBS_DIM), obs_std=np.ones(OBS_DIM))
    with torch.no_grad():
        for parameter in policy.denoiser.parameters():
            parameter.copy_(torch.randn_like(parameter).mul(0.2).half().float())
    return policy.eval()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CLASSES))
def test_a_class_checkpoint_rebuilds_its_network_and_samples_bit_identical_actions(name, tmp_path):
    from fasa.policies.diffusion_policy.dit import DiT
    from fasa.policies.diffusion_policy.objective import DDPMObjective, FlowMatchingObjective
    from fasa.policies.diffusion_policy.unet import ConditionalUnet1D

    policy = class_policy(name)
    policy.save(tmp_path / "ck")
    stored = json.loads((tmp_path / "ck" / "config.json").read_text())["config"]
    assert {k: stored[k] for k in CLASSES[name] if k != "down_dims"} == {
        k: v for k, v in CLASSES[name].items() if k != "down_dims"
    }
    loaded = DiffusionPolicy.load(tmp_path / "ck")
    network = DiT if loaded.config.denoiser == "dit" else ConditionalUnet1D
    objective = FlowMatchingObjective if loaded.config.objective == "flow" else DDPMObjective
    assert type(loaded.denoiser) is network and type(loaded.objective) is objective
    assert (loaded.sampler_name, loaded.base_steps) == (CLASSES[name]["sampler"], CLASSES[name]["num_inference_steps"])
    if network is DiT:  # weights named for what they are
        assert all(k.startswith("denoiser.") for k in loaded.state_dict() if k not in ("obs_mean", "obs_std"))
    encoding = policy.encode(observation())
    for steps in (1, 5, 12):
        a = policy.generate(encoding, steps, torch.Generator().manual_seed(2))
        b = loaded.generate(loaded.encode(observation()), steps, torch.Generator().manual_seed(2))
        np.testing.assert_array_equal(a, b)
        assert a.shape == (8, ACT_DIM) and np.all(np.abs(a) <= 1.0)
    traced = loaded.trace_for_inference()
    assert traced.traced
    np.testing.assert_allclose(
        traced.generate(encoding, 5, torch.Generator().manual_seed(2)),
        policy.generate(encoding, 5, torch.Generator().manual_seed(2)),
        atol=1e-5,
    )


def test_a_flow_policy_takes_euler_at_any_step_count_and_a_ddpm_one_refuses_it():
    flow_policy = class_policy("flow")
    with pytest.raises(ValueError, match="the flow objective samples with"):
        flow_policy.use_sampler("ddim", 10)
    flow_policy.use_sampler("euler", 500)  # no noise schedule bounds a flow's steps
    assert flow_policy.generate(flow_policy.encode(observation()), 32).shape == (8, ACT_DIM)
    with pytest.raises(ValueError, match="the ddpm objective samples with"):
        small_policy().use_sampler("euler", 10)
    with pytest.raises(ValueError, match=r"base_steps must be in \[1, 100\]"):
        small_policy().use_sampler("ddim", 101)
