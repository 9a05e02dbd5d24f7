"""The RDT-style diffusion transformer: a real transformer over the action chunk, conditioned as RDT and DiT do."""

import pytest
import torch

from fasa.policies.diffusion_policy import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.dit import DiT, DiTBlock, build_dit
from fasa.policies.diffusion_policy.registry import build_denoiser
from fasa.policies.diffusion_policy.tracing import traced_denoiser
from fasa.policies.diffusion_policy.unet import ConditionalUnet1D

OBS_DIM, ACT_DIM, HORIZON = 30, 4, 16


def config(**overrides) -> DiffusionPolicyConfig:
    fields = dict(obs_dim=OBS_DIM, act_dim=ACT_DIM, denoiser="dit", dit_width=32, dit_depth=2, dit_heads=4)
    return DiffusionPolicyConfig(**fields | overrides)


def randomized(seed: int = 0, **overrides) -> DiT:
    """A DiT whose zero-initialized layers are random too, as after training."""
    torch.manual_seed(seed)
    dit = build_dit(config(**overrides)).eval()
    with torch.no_grad():
        for parameter in dit.parameters():
            parameter.normal_(0.0, 0.2)
    return dit


def inputs(batch: int = 1, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    sample = torch.randn(batch, HORIZON, ACT_DIM, generator=generator)
    condition = torch.randn(batch, 2 * OBS_DIM, generator=generator)
    return sample, condition


def test_the_registry_builds_a_transformer_not_the_unet():
    dit = build_denoiser(config())
    assert type(dit) is DiT and not isinstance(dit, ConditionalUnet1D)
    names = set(dict(dit.named_parameters()))
    assert {"blocks.0.self_attention.query.weight", "blocks.1.cross_attention.key_value.weight"} <= names
    assert {"blocks.0.self_attention.query_norm.weight", "blocks.0.cross_attention.key_norm.weight"} <= names
    assert not any(name.startswith(("down.", "mid.", "up.")) for name in names)  # the U-Net's levels
    assert len(dit.blocks) == 2 and all(isinstance(block, DiTBlock) for block in dit.blocks)
    norms = [m for m in dit.modules() if isinstance(m, torch.nn.RMSNorm)]
    assert norms and not any(isinstance(m, (torch.nn.LayerNorm, torch.nn.GroupNorm)) for m in dit.modules())


@pytest.mark.parametrize("timestep", [torch.tensor([7, 70]), torch.tensor([7.5, 999.0]), torch.tensor(3)])
def test_one_output_per_action_token_for_integer_and_float_timesteps(timestep):
    dit = randomized()
    sample, condition = inputs(batch=2)
    out = dit(sample, timestep, condition)
    assert out.shape == (2, HORIZON, ACT_DIM) and torch.isfinite(out).all()


def test_adaln_zero_starts_as_the_zero_map_with_identity_blocks():
    torch.manual_seed(0)
    dit = build_dit(config()).eval()
    sample, condition = inputs(batch=3)
    assert torch.equal(dit(sample, torch.tensor([1, 50, 99]), condition), torch.zeros(3, HORIZON, ACT_DIM))
    tokens, conditioning, context = torch.randn(3, HORIZON, 32), torch.randn(3, 32), torch.randn(3, 2, 32)
    for block in dit.blocks:
        assert torch.equal(block(tokens, conditioning, context), tokens)
    # the zero gates still pass gradients: one optimizer step leaves the zero map
    loss = (dit(sample, torch.tensor([1, 50, 99]), condition) - 1).square().mean()
    loss.backward()
    assert dit.action_out.weight.grad.abs().sum() > 0
    torch.optim.SGD(dit.parameters(), lr=0.1).step()
    assert dit(sample, torch.tensor([1, 50, 99]), condition).abs().sum() > 0


def test_the_output_depends_on_the_timestep_the_condition_and_each_frame():
    dit = randomized()
    sample, condition = inputs()
    reference = dit(sample, torch.tensor([10]), condition)
    assert not torch.allclose(dit(sample, torch.tensor([60]), condition), reference)
    assert not torch.allclose(dit(sample, torch.tensor([10.0 + 0.5]), condition), reference)  # flow times are floats
    for frame in range(2):  # one condition token per observed frame, and every one is read
        changed = condition.clone()
        changed[:, frame * OBS_DIM : (frame + 1) * OBS_DIM] += 1.0
        assert not torch.allclose(dit(sample, torch.tensor([10]), changed), reference)
    # the tokens attend to each other: changing one action changes the others' outputs
    moved = sample.clone()
    moved[:, 0] += 1.0
    assert not torch.allclose(dit(moved, torch.tensor([10]), condition)[:, 1:], reference[:, 1:])


def test_a_batch_is_its_samples_one_by_one():
    dit = randomized()
    sample, condition = inputs(batch=3)
    timesteps = torch.tensor([3, 30, 90])
    whole = dit(sample, timesteps, condition)
    for i in range(3):
        torch.testing.assert_close(dit(sample[i : i + 1], timesteps[i : i + 1], condition[i : i + 1]), whole[i : i + 1])


@pytest.mark.parametrize("dtype", [torch.long, torch.float32])
def test_traces_and_freezes_to_the_same_outputs(dtype):
    dit = randomized()
    traced = traced_denoiser(dit, (HORIZON, ACT_DIM), 2 * OBS_DIM, dtype)
    assert traced is not None
    sample, condition = inputs()
    for step in (0, 5, 99):
        timestep = torch.tensor(step, dtype=dtype)  # samplers hand out 0-d timesteps
        with torch.inference_mode():
            torch.testing.assert_close(traced(sample, timestep, condition), dit(sample, timestep, condition))


def test_config_validation_names_the_bad_transformer_field():
    with pytest.raises(ValueError, match=r"self.dit_width=30, self.dit_heads=4"):
        config(dit_width=30)
    with pytest.raises(ValueError, match=r"self.dit_depth=0"):
        config(dit_depth=0)
    # the U-Net's shape rules do not bind a transformer (no downsampling of the horizon)
    assert config(pred_horizon=10, down_dims=(64, 128, 256), n_groups=7).pred_horizon == 10
    with pytest.raises(ValueError, match="pred_horizon must be divisible by 4"):
        config(denoiser="unet1d", pred_horizon=10)
