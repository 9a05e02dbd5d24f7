"""The visuomotor Diffusion Policy: its image encoder conditions the denoiser and is FASA's visual feature."""

import numpy as np
import pytest
import torch

from fasa import FASAConfig, FASARuntime
from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from fasa.policies.diffusion_policy.vision import random_shift

STATE_DIM, ACT_DIM, SIDE = 29, 4, 32


def rgb_policy(seed=0):
    torch.manual_seed(seed)
    config = DiffusionPolicyConfig(
        obs_dim=STATE_DIM,
        act_dim=ACT_DIM,
        down_dims=(16, 32, 64),
        num_inference_steps=10,
        image_size=SIDE,
        vision_feature_dim=24,
        encoder_channels=(8, 16),
    )
    return DiffusionPolicy(config, obs_mean=np.zeros(STATE_DIM), obs_std=np.ones(STATE_DIM)).eval()


def observation(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "state": rng.normal(size=(2, STATE_DIM)).astype(np.float32),
        "rgb": rng.integers(0, 256, size=(2, SIDE, SIDE, 3), dtype=np.uint8),
    }


def test_config_checks_the_image_size_against_the_encoder():
    assert DiffusionPolicyConfig(obs_dim=29, act_dim=4, image_size=64).global_cond_dim == 2 * (29 + 256)
    with pytest.raises(ValueError, match="multiple of 16"):
        DiffusionPolicyConfig(obs_dim=29, act_dim=4, image_size=60)


def test_the_visual_feature_is_the_encoder_output_of_the_current_frame():
    policy = rgb_policy()
    obs = observation()
    encoding = policy.encode(obs)
    with torch.inference_mode():
        features = policy.encoder(torch.from_numpy(obs["rgb"]))
    np.testing.assert_allclose(encoding.vision, features[-1].numpy(), rtol=1e-5, atol=1e-6)
    assert encoding.vision.shape == (24,)
    # the condition holds both frames' features beside their states, as the denoiser sees them
    expected = torch.cat([features, torch.from_numpy(obs["state"])], dim=-1).reshape(1, -1)
    np.testing.assert_allclose(encoding.condition.numpy(), expected.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(encoding.qpos, obs["state"][-1, :9], rtol=1e-6)
    # a different image changes the feature, the same image does not
    other = dict(obs, rgb=observation(1)["rgb"])
    assert not np.allclose(policy.encode(other).vision, encoding.vision)
    np.testing.assert_array_equal(policy.encode(obs).vision, encoding.vision)


def test_the_encoder_runs_once_per_request(monkeypatch):
    policy = rgb_policy()
    calls = []
    original = policy.encoder.forward
    monkeypatch.setattr(policy.encoder, "forward", lambda frames: calls.append(frames.shape) or original(frames))
    runtime = FASARuntime(policy, FASAConfig(base_steps=10))
    result = runtime.act(observation(), force=np.zeros(6), generator=torch.Generator().manual_seed(0))
    assert calls == [(2, SIDE, SIDE, 3)]  # both observed frames in one forward, none in the denoising loop
    assert result.actions.shape == (8, ACT_DIM) and result.decision.delta_vision is None  # no previous frame yet
    second = runtime.act(observation(1), force=np.zeros(6), generator=torch.Generator().manual_seed(0))
    assert len(calls) == 2 and second.decision.delta_vision is not None


def test_bad_observations_name_what_is_wrong():
    policy = rgb_policy()
    with pytest.raises(ValueError, match="'state'"):
        policy.encode(observation()["state"])
    with pytest.raises(ValueError, match="uint8"):
        policy.encode(dict(observation(), rgb=observation()["rgb"].astype(np.float32)))
    with pytest.raises(ValueError, match="uint8"):
        policy.encode(dict(observation(), rgb=np.zeros((2, 16, 16, 3), np.uint8)))


def test_the_encoder_trains_with_the_denoiser():
    policy = rgb_policy().train()
    obs = observation()
    frames = torch.from_numpy(obs["rgb"])[None].repeat(3, 1, 1, 1, 1)
    state = torch.from_numpy(obs["state"])[None].repeat(3, 1, 1)
    loss = policy.compute_loss(state, torch.zeros(3, 16, ACT_DIM), policy.noise_scheduler(), frames)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    with pytest.raises(ValueError, match="camera frames"):
        policy.compute_loss(state, torch.zeros(3, 16, ACT_DIM), policy.noise_scheduler())


def test_save_load_and_trace_keep_the_actions(tmp_path):
    policy = rgb_policy()
    policy.save(tmp_path / "ck")
    loaded = DiffusionPolicy.load(tmp_path / "ck")
    assert loaded.config == policy.config and loaded.encoder is not None
    obs = observation()
    a = policy.generate(policy.encode(obs), 5, torch.Generator().manual_seed(2))
    b = loaded.generate(loaded.encode(obs), 5, torch.Generator().manual_seed(2))
    np.testing.assert_allclose(a, b, atol=3e-2)  # fp16 storage
    traced = loaded.trace_for_inference().generate(loaded.encode(obs), 5, torch.Generator().manual_seed(2))
    np.testing.assert_allclose(traced, b, atol=1e-5)


def test_random_shift_moves_a_samples_frames_together():
    frames = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (6, 2, SIDE, SIDE, 3), dtype=np.uint8))
    assert random_shift(frames, 0) is frames
    shifted = random_shift(frames, 3, torch.Generator().manual_seed(0))
    assert shifted.shape == frames.shape and shifted.dtype == torch.uint8
    for b in range(6):
        # one (dy, dx) per sample: some offset in [-3, 3]^2 maps both frames onto the originals
        matches = [
            (dy, dx)
            for dy in range(-3, 4)
            for dx in range(-3, 4)
            if all(
                torch.equal(
                    shifted[b, t, max(0, -dy) : SIDE - max(0, dy), max(0, -dx) : SIDE - max(0, dx)],
                    frames[b, t, max(0, dy) : SIDE + min(0, dy), max(0, dx) : SIDE + min(0, dx)],
                )
                for t in range(2)
            )
        ]
        assert len(matches) == 1
    assert not torch.equal(shifted, frames)


def test_the_privileged_head_teaches_the_encoder_and_is_checked():
    torch.manual_seed(0)
    config = DiffusionPolicyConfig(
        obs_dim=STATE_DIM,
        act_dim=ACT_DIM,
        down_dims=(16, 32, 64),
        image_size=SIDE,
        vision_feature_dim=24,
        encoder_channels=(8, 16),
        privileged_dim=5,
    )
    policy = DiffusionPolicy(config).train()
    obs = observation()
    frames = torch.from_numpy(obs["rgb"])[None].repeat(3, 1, 1, 1, 1)
    state = torch.from_numpy(obs["state"])[None].repeat(3, 1, 1)
    actions, scheduler = torch.zeros(3, 16, ACT_DIM), policy.noise_scheduler()
    target = torch.randn(3, 2, 5)
    parts = policy.losses(state, actions, scheduler, frames, target)
    # the auxiliary term is the head's regression error on each frame's feature
    with torch.no_grad():
        features = policy.encoder(frames.reshape(6, SIDE, SIDE, 3)).reshape(3, 2, 24)
        expected = torch.nn.functional.mse_loss(policy.privileged_head(features), target)
    torch.testing.assert_close(parts["privileged"].detach(), expected)
    # its gradient alone reaches the encoder
    parts["privileged"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.unet.parameters())
    with pytest.raises(ValueError, match="privileged states of shape"):
        policy.compute_loss(state, actions, scheduler, frames)
    with pytest.raises(ValueError, match="privileged_dim"):
        DiffusionPolicyConfig(obs_dim=STATE_DIM, act_dim=ACT_DIM, privileged_dim=5)  # a state policy has no head
