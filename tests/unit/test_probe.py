"""The denoiser-consistency probe: its rule, its range, its call count and its reuse."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fasa.config import FASAConfig
from fasa.controller import Decision
from fasa.modes import mode_config
from fasa.probe import probe_range, probe_steps, sample_probed
from fasa.runtime import FASARuntime
from fasa.sampling import FlowMatchingSampler, initial_noise

POLICY = Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1"


def test_rule_is_probeflows():
    # steps = clip(2 + 2 floor((1 - cos) / tau), lo, hi)
    assert probe_steps(1.0, 0.1, 2, 20) == 2
    assert probe_steps(0.75, 0.1, 2, 20) == 6  # floor(0.25 / 0.1) = 2
    assert probe_steps(0.71, 0.1, 2, 20) == 6
    assert probe_steps(0.69, 0.1, 2, 20) == 8
    assert probe_steps(-1.0, 0.1, 2, 20) == 20  # 2 + 2 * 20 = 42, clipped
    assert probe_steps(1.0, 0.1, 4, 16) == 4  # the floor lifts ProbeFlow's 2
    assert probe_steps(math.nan, 0.1, 4, 16) == 16  # no agreement measured: the most steps


@pytest.mark.parametrize("tau", [0.0, -0.1])
def test_rule_refuses_a_tau_that_is_not_positive(tau):
    with pytest.raises(ValueError, match="tau must be > 0"):
        probe_steps(0.5, tau, 2, 16)


def _decision(steps, s_min, s_max):
    return Decision(steps=steps, s_min=s_min, s_max=s_max, alpha=1.0, motion_index=0.0, s_opt=s_min)


def test_range_is_fixed_for_a_baseline_config_and_fasas_range_otherwise():
    fixed = FASAConfig(base_steps=16, mode="baseline", min_steps=4, probe_tau=0.01)
    assert probe_range(fixed, _decision(16, 8.0, 16.0)) == (4, 16)
    adaptive = FASAConfig(base_steps=16, min_steps=3, probe_tau=0.01)
    assert probe_range(adaptive, _decision(6, 4.2, 9.7)) == (5, 9)
    # the probe's own two evaluations are the floor, and an empty range collapses onto it
    assert probe_range(FASAConfig(base_steps=16, min_steps=1, probe_tau=0.01), _decision(1, 1.0, 1.4)) == (2, 2)
    with pytest.raises(ValueError, match="max_steps >= 2"):
        probe_range(FASAConfig(base_steps=16, mode="baseline", min_steps=1, max_steps=1), _decision(1, 1, 1))


class CountingField:
    """A velocity field that depends on the sample and the time, counting its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self, sample, t, condition):
        self.calls += 1
        return torch.sin(3 * sample) * t[:, None, None] + condition


def _flow_run(tau, lo, hi):
    field, shape, condition = CountingField(), (1, 8, 3), torch.full((1, 1, 3), 0.2)
    sample, outcome = sample_probed(
        FlowMatchingSampler(),
        field,
        shape,
        tau,
        lo,
        hi,
        condition=condition,
        generator=torch.Generator().manual_seed(7),
    )
    plain = FlowMatchingSampler().sample(
        CountingField(), shape, outcome.steps, condition=condition, generator=torch.Generator().manual_seed(7)
    )
    return sample, plain, outcome, field.calls


def test_flow_probe_routed_to_two_is_the_two_step_run_at_two_calls():
    sample, plain, outcome, calls = _flow_run(tau=10.0, lo=2, hi=20)
    assert outcome.steps == 2 and outcome.calls == 2 == calls
    assert torch.equal(sample, plain)


def test_flow_probe_reuses_the_t1_call_when_it_routes_higher():
    sample, plain, outcome, calls = _flow_run(tau=1e-9, lo=2, hi=6)
    assert outcome.steps == 6
    assert outcome.calls == calls == 2 + 6 - 1  # the run's first call (t = 1 on the noise) is the probe's
    assert torch.equal(sample, plain)


def test_flow_probe_cosine_is_that_of_probeflows_velocities():
    field, shape, condition = CountingField(), (1, 8, 3), torch.full((1, 1, 3), 0.2)
    noise = initial_noise(shape, torch.Generator().manual_seed(7))
    v1 = field(noise, torch.ones(1), condition)
    v_half = field(noise - 0.5 * v1, torch.full((1,), 0.5), condition)
    expected = float(torch.nn.functional.cosine_similarity(v1.flatten(), v_half.flatten(), dim=0))
    _, _, outcome, _ = _flow_run(tau=10.0, lo=2, hi=20)
    assert outcome.cosine == pytest.approx(expected, abs=1e-6)


@pytest.fixture(scope="module")
def policy():
    from fasa.policies.diffusion_policy.modeling import DiffusionPolicy

    policy = DiffusionPolicy.load(POLICY)
    policy.use_sampler("ddim", 16)
    return policy


def _observation(policy):
    rng = np.random.default_rng(3)
    c = policy.config
    return (policy.normalizer.mean.numpy() + rng.normal(size=(c.obs_horizon, c.obs_dim)) * 0.1).astype(np.float32)


@pytest.mark.slow
@pytest.mark.parametrize("sampler,extra", [("ddim", 2), ("dpm", 1)])
def test_diffusion_probe_counts_its_calls_and_samples_what_generate_samples(policy, sampler, extra):
    policy.use_sampler(sampler, 16)
    encoding = policy.encode(_observation(policy))
    calls = []
    hook = policy.denoiser.register_forward_hook(lambda module, inputs, output: calls.append(1))
    try:
        # routed to lo: both probe calls are the run's first two
        at_lo, outcome = policy.generate_probed(encoding, 1e9, 4, 16, torch.Generator().manual_seed(5))
        assert (outcome.steps, outcome.calls, len(calls)) == (4, 4, 4)
        assert np.array_equal(at_lo, policy.generate(encoding, 4, torch.Generator().manual_seed(5)))
        calls.clear()
        # routed higher: a DDIM run starts at another timestep (nothing reused); DPM-Solver++'s
        # "trailing" schedules all start at the noisiest one, so its first call is the probe's
        higher, outcome = policy.generate_probed(encoding, 1e-9, 4, 10, torch.Generator().manual_seed(5))
        assert outcome.steps == 10
        assert outcome.calls == len(calls) == 10 + extra
        assert np.array_equal(higher, policy.generate(encoding, 10, torch.Generator().manual_seed(5)))
    finally:
        hook.remove()
        policy.use_sampler("ddim", 16)


def test_runtime_counts_the_probes_calls_as_the_requests_steps(policy):
    config = mode_config("probe[min=4,tau=1e-9]", 16, None)
    runtime = FASARuntime(policy, config)
    result = runtime.act(_observation(policy), generator=torch.Generator().manual_seed(1))
    assert result.probe is not None and result.probe.steps == 16
    assert result.steps == result.probe.calls == 18  # sixteen steps and the probe's two evaluations
    assert result.decision.steps == 16  # the controller's ceiling, which the probe chose in


def test_runtime_refuses_a_probe_config_for_a_policy_without_generate_probed(policy):
    class Plain:
        base_steps = 16

        def encode(self, observation):
            return policy.encode(observation)

        def generate(self, encoding, num_steps, generator=None):
            return policy.generate(encoding, num_steps, generator)

    with pytest.raises(TypeError, match="generate_probed"):
        FASARuntime(Plain(), FASAConfig(base_steps=16, mode="baseline", probe_tau=0.01))


def test_a_flow_policy_probes_with_probeflows_velocities_and_reuses_them_at_two_steps():
    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
    from fasa.train import TrainArgs

    torch.manual_seed(0)
    fields = TrainArgs(policy_class="flow", dit_width=16, dit_depth=1, dit_heads=2).policy_fields()
    policy = DiffusionPolicy(DiffusionPolicyConfig(obs_dim=42, act_dim=4, **fields)).eval()
    with torch.no_grad():
        for parameter in policy.denoiser.parameters():  # an untrained DiT is the zero map: give it a field
            parameter.copy_(torch.randn_like(parameter) * 0.2)
    encoding = policy.encode(np.zeros((policy.config.obs_horizon, 42), np.float32))
    calls = []
    hook = policy.denoiser.register_forward_hook(lambda module, inputs, output: calls.append(1))
    try:
        at_two, outcome = policy.generate_probed(encoding, 1e9, 2, 10, torch.Generator().manual_seed(3))
        assert (outcome.steps, outcome.calls, len(calls)) == (2, 2, 2)
        assert np.array_equal(at_two, policy.generate(encoding, 2, torch.Generator().manual_seed(3)))
        calls.clear()
        at_ten, outcome = policy.generate_probed(encoding, 1e-9, 2, 10, torch.Generator().manual_seed(3))
        assert (outcome.steps, outcome.calls, len(calls)) == (10, 11, 11)  # the t = 1 call is shared
        assert np.array_equal(at_ten, policy.generate(encoding, 10, torch.Generator().manual_seed(3)))
    finally:
        hook.remove()
