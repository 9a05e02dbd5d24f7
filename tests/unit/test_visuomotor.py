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
    loss = policy.compute_loss(state, torch.zeros(3, 16, ACT_DIM), frames)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    with pytest.raises(ValueError, match="camera frames"):
        policy.compute_loss(state, torch.zeros(3, 16, ACT_DIM))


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
    actions = torch.zeros(3, 16, ACT_DIM)
    target = torch.randn(3, 2, 5)
    parts = policy.losses(state, actions, frames, target)
    # the auxiliary term is the head's regression error on each frame's feature
    with torch.no_grad():
        features = policy.encoder(frames.reshape(6, SIDE, SIDE, 3)).reshape(3, 2, 24)
        expected = torch.nn.functional.mse_loss(policy.privileged_head(features), target)
    torch.testing.assert_close(parts["privileged"].detach(), expected)
    # its gradient alone reaches the encoder
    parts["privileged"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.denoiser.parameters())
    with pytest.raises(ValueError, match="privileged states of shape"):
        policy.compute_loss(state, actions, frames)
    with pytest.raises(ValueError, match="privileged_dim"):
        DiffusionPolicyConfig(obs_dim=STATE_DIM, act_dim=ACT_DIM, privileged_dim=5)  # a state policy has no head


def completing_policy(seed=0):
    """A visuomotor policy on a small state policy's denoiser: state dims 0-17 and 20 come from
    the 21-d rgb state, dims 18 and 19 from the camera, dim 21 follows from them."""
    torch.manual_seed(seed)
    state_config = DiffusionPolicyConfig(obs_dim=22, act_dim=ACT_DIM, down_dims=(16, 32, 64), num_inference_steps=10)
    rng = np.random.default_rng(seed)
    state_policy = DiffusionPolicy(state_config, obs_mean=rng.normal(size=22), obs_std=rng.uniform(0.5, 2, size=22))
    completion = [*range(18), -1, -1, 20, -2]
    no_map = (np.zeros((1, 21 + 2)), np.zeros(1))  # set below, directly in normalized units
    policy = DiffusionPolicy.completing(
        state_policy, completion, SIDE, 24, obs_mean=np.zeros(21), obs_std=np.ones(21), derived_map=no_map
    )
    completion = policy.completion
    completion.derived_weight[0, 3], completion.derived_weight[0, 21], completion.derived_bias[0] = 2.0, -1.0, 0.5
    return state_policy, policy.eval()


def test_a_completing_policy_feeds_the_state_policys_denoiser_the_estimated_state():
    state_policy, policy = completing_policy()
    c = policy.config
    assert (c.estimated_dims, c.derived_dims, c.global_cond_dim) == (2, 1, state_policy.config.global_cond_dim)
    for name, tensor in state_policy.denoiser.state_dict().items():
        torch.testing.assert_close(policy.denoiser.state_dict()[name], tensor)
    rng = np.random.default_rng(3)
    obs = {
        "state": rng.normal(size=(2, 21)).astype(np.float32),
        "rgb": rng.integers(0, 256, size=(2, SIDE, SIDE, 3), dtype=np.uint8),
    }
    encoding = policy.encode(obs)
    completed = encoding.condition.reshape(2, 22)
    state = torch.from_numpy(obs["state"])
    with torch.inference_mode():
        features = policy.encoder(torch.from_numpy(obs["rgb"]))
        estimate = policy.completion.head(torch.cat([features, state], dim=-1))
    # copied dims are the rgb state's, normalized as the state policy normalizes them
    for target, source in [*((i, i) for i in range(18)), (20, 20)]:
        expected = (state[:, source] - state_policy.normalizer.mean[target]) / state_policy.normalizer.std[target]
        torch.testing.assert_close(completed[:, target], expected)
    # the camera-only dims are the head's estimate, in order, and the derived one follows from
    # them and the rgb state: 2 x rgb state dim 3 - the first estimate + 0.5 (normalized units)
    torch.testing.assert_close(completed[:, [18, 19]], estimate)
    torch.testing.assert_close(completed[:, 21], 2 * state[:, 3] - estimate[:, 0] + 0.5)
    # FASA's visual feature is still the encoder output of the current frame
    np.testing.assert_allclose(encoding.vision, features[-1].numpy(), rtol=1e-5, atol=1e-6)
    assert policy.generate(encoding, 3).shape == (8, ACT_DIM)


def test_a_completing_policy_trains_its_encoder_and_head_only(tmp_path):
    _, policy = completing_policy()
    policy.train()
    frames = torch.randint(0, 256, (3, 2, SIDE, SIDE, 3), dtype=torch.uint8)
    state, actions = torch.randn(3, 2, 21), torch.zeros(3, 16, ACT_DIM)
    target = torch.randn(3, 2, 2)
    parts = policy.losses(state, actions, frames, target, denoise=False)
    assert set(parts) == {"estimate", "loss"}
    parts["loss"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    assert all(p.grad is not None for p in policy.completion.head.parameters())
    assert not any(p.requires_grad for p in policy.denoiser.parameters())
    with pytest.raises(ValueError, match="estimated dims' normalized targets of shape"):
        policy.losses(state, actions, frames, target[..., :1])
    # the completion and the state normalization survive a save and load, under the shipped names
    stored = {"state_head.weight", "state_head.bias", "completed_mean", "completed_std", "derived_weight"}
    assert stored <= set(policy.state_dict())
    policy.eval().save(tmp_path / "p")
    loaded = DiffusionPolicy.load(tmp_path / "p")
    assert loaded.config.state_completion == policy.config.state_completion
    torch.testing.assert_close(loaded.completion.target.std, policy.completion.target.std.half().float())
    torch.testing.assert_close(loaded.completion.derived_weight, policy.completion.derived_weight)


def test_state_completion_is_validated():
    base = dict(obs_dim=21, act_dim=ACT_DIM, image_size=SIDE)
    with pytest.raises(ValueError, match="at least one"):
        DiffusionPolicyConfig(**base, state_completion=list(range(21)))
    with pytest.raises(ValueError, match="rgb state dims 0..20"):
        DiffusionPolicyConfig(**base, state_completion=[*range(18), 21, -1])
    with pytest.raises(ValueError, match="proprio dims first"):
        DiffusionPolicyConfig(**base, state_completion=[*range(1, 19), -1])
    with pytest.raises(ValueError, match="visuomotor"):
        DiffusionPolicyConfig(obs_dim=21, act_dim=ACT_DIM, state_completion=[*range(18), -1])


def test_spatial_softmax_reads_where_a_spot_is():
    from fasa.policies.diffusion_policy.vision import PlainConvEncoder, SpatialSoftmax

    pool = SpatialSoftmax(channels=1, keypoints=1)
    with torch.no_grad():
        pool.to_maps.weight.fill_(1.0)
        pool.to_maps.bias.zero_()
    image = torch.zeros(1, 1, 9, 17)
    image[0, 0, 2, 12] = 50.0  # a sharp spot: row 2 of 9, column 12 of 17
    x, y = pool(image)[0].tolist()
    assert x == pytest.approx(-1 + 2 * 12 / 16, abs=1e-4) and y == pytest.approx(-1 + 2 * 2 / 8, abs=1e-4)
    # the keypoint encoder keeps its last map's resolution and feeds 2 numbers per keypoint on
    encoder = PlainConvEncoder(32, feature_dim=10, channels=(8, 16), keypoints=6)
    assert encoder(torch.zeros(3, 32, 32, 3, dtype=torch.uint8)).shape == (3, 10)
    assert encoder.project[1].in_features == 12
    with pytest.raises(ValueError, match="encoder_keypoints"):
        DiffusionPolicyConfig(obs_dim=29, act_dim=4, image_size=64, encoder_keypoints=-1)
