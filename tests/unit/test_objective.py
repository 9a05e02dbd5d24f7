"""The objectives: flow matching is pi0's, not a DDPM in disguise; the registry and the CLI's table agree."""

import pytest
import torch

from fasa.policies.diffusion_policy import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.configuration import OBJECTIVE_KINDS
from fasa.policies.diffusion_policy.objective import FLOW_TIME_SCALE, DDPMObjective, FlowMatchingObjective
from fasa.policies.diffusion_policy.registry import OBJECTIVES

OBS_DIM, ACT_DIM = 30, 4


def flow(**overrides) -> FlowMatchingObjective:
    fields = dict(obs_dim=OBS_DIM, act_dim=ACT_DIM, objective="flow", sampler="euler", num_inference_steps=10)
    return FlowMatchingObjective(DiffusionPolicyConfig(**fields | overrides))


class Recorder:
    """A denoiser that records what it is called with and answers ``answer(sample, timestep)``."""

    def __init__(self, answer=lambda sample, timestep: torch.zeros_like(sample)):
        self.answer, self.calls = answer, []

    def __call__(self, sample, timestep, condition):
        self.calls.append((sample.clone(), torch.as_tensor(timestep).clone(), condition))
        return self.answer(sample, timestep)


def test_the_loss_regresses_the_velocity_noise_minus_actions_at_the_sampled_time():
    objective = flow()
    actions = torch.rand(64, 16, ACT_DIM) * 2 - 1
    condition = torch.randn(64, 2 * OBS_DIM)
    recorder = Recorder()
    torch.manual_seed(7)
    loss = objective.loss(recorder, actions, condition)
    torch.manual_seed(7)  # the same draws, in the objective's order: the noise, then the times
    noise = torch.randn_like(actions)
    time = torch.rand(64).pow(1 / 1.5) * 0.999 + 0.001
    ((noisy, timestep, seen),) = recorder.calls
    assert seen is condition and timestep.dtype == torch.float32
    torch.testing.assert_close(timestep, time * FLOW_TIME_SCALE)
    torch.testing.assert_close(noisy, time[:, None, None] * noise + (1 - time[:, None, None]) * actions)
    torch.testing.assert_close(loss, (noise - actions).square().mean())  # a zero prediction's error is the target

    # a denoiser that answers exactly noise - actions scores zero
    exact = Recorder(lambda sample, timestep: noise - actions)
    torch.manual_seed(7)
    assert objective.loss(exact, actions, condition).item() == 0.0


@pytest.mark.parametrize(("alpha", "mean"), [(1.5, 0.6), (1.0, 0.5)])
def test_training_times_follow_pi0s_beta_or_uniformly(alpha, mean):
    times = flow(flow_time_alpha=alpha).sample_time(400_000, generator=torch.Generator().manual_seed(0))
    assert times.min() >= 0.001 and times.max() <= 1.0
    beta = (times - 0.001) / 0.999
    assert beta.mean().item() == pytest.approx(mean, abs=3e-3)  # Beta(a, 1) has mean a / (a + 1)
    for q in (0.1, 0.5, 0.9):  # its CDF is t ** a: Beta(1.5, 1) puts most mass near t = 1 (noise)
        assert (beta <= q).float().mean().item() == pytest.approx(q**alpha, abs=3e-3)


def test_euler_lands_exactly_on_the_target_of_a_straight_flow():
    """For one target chunk, the true velocity is (x_t - a) / t: straight paths, which Euler integrates
    exactly at any step count, through the objective's time scale."""
    objective = flow()
    target = torch.rand(1, 16, ACT_DIM) * 1.6 - 0.8

    def velocity(sample, timestep, condition):
        return (sample - target) / (timestep / FLOW_TIME_SCALE)

    for steps in (1, 3, 10, 32):
        out = objective.sampler("euler").sample(velocity, (1, 16, ACT_DIM), steps, condition=None)
        torch.testing.assert_close(objective.finish(out), target, atol=1e-5, rtol=0)


def test_the_sampler_hands_flow_times_from_one_to_zero_scaled():
    recorder = Recorder()
    flow().sampler("euler").sample(recorder, (2, 16, ACT_DIM), 4, condition="c")
    times = [timestep.tolist() for _, timestep, _ in recorder.calls]
    assert times == [[t * FLOW_TIME_SCALE] * 2 for t in (1.0, 0.75, 0.5, 0.25)]


def test_each_objective_refuses_the_others_samplers():
    with pytest.raises(ValueError, match=r"the flow objective samples with \['euler'\], got sampler 'ddim'"):
        flow().sampler("ddim")
    ddpm = DDPMObjective(DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM))
    with pytest.raises(ValueError, match=r"the ddpm objective samples with \['ddpm', 'ddim', 'dpm'\], got sampler"):
        ddpm.sampler("euler")
    with pytest.raises(ValueError, match=r"sampler must be one of \('euler',\) for the 'flow' objective"):
        DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, objective="flow", sampler="dpm")


def test_flow_clamps_to_the_action_range_and_has_no_step_bound():
    objective = flow()
    assert objective.max_steps is None and objective.timestep_dtype == torch.float32
    torch.testing.assert_close(objective.finish(torch.tensor([2.0, -3.0, 0.5])), torch.tensor([1.0, -1.0, 0.5]))
    unclipped = flow(clip_sample=False).finish(torch.tensor([2.0]))
    assert unclipped.item() == 2.0
    config = DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, objective="flow", sampler="euler")
    assert config.max_steps is None
    assert DiffusionPolicyConfig(**config.to_dict() | {"num_inference_steps": 500}).num_inference_steps == 500
    with pytest.raises(ValueError, match=r"self.flow_time_alpha=0.0"):
        DiffusionPolicyConfig(**config.to_dict() | {"flow_time_alpha": 0.0})


def test_the_registry_and_the_command_lines_table_agree():
    assert set(OBJECTIVES) == set(OBJECTIVE_KINDS)
    base = DiffusionPolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM)
    for name, kind in OBJECTIVE_KINDS.items():
        objective = OBJECTIVES[name](
            DiffusionPolicyConfig(**base.to_dict() | {"objective": name, "sampler": kind.samplers[0]})
        )
        assert objective.samplers == kind.samplers
        assert (objective.max_steps is not None) == kind.bounded_steps
        for sampler in kind.samplers:
            assert hasattr(objective.sampler(sampler), "sample")
