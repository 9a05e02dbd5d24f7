"""Continuous batching gives every sample what it gets alone, whatever step counts it is batched with.

Golden references are the project's own samplers (diffusers' schedulers through
DiffusersSampler, FlowMatchingSampler) run one sample at a time.
"""

import threading
from pathlib import Path

import pytest
import torch

from fasa.sampling import DiffusersSampler, FlowMatchingSampler, make_scheduler
from fasa.serve.batching import (
    Abandoned,
    BatchWorker,
    ContinuousBatch,
    DDIMKernel,
    FlowEulerKernel,
    SampleRequest,
    SchedulerKernel,
    batching_for,
    kernel_for,
)

POLICY = Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1"
SHAPE = (16, 4)
COND = 12
MIXED = [16, 1, 3, 16, 7, 10, 2, 5]


class ToyDenoiser(torch.nn.Module):
    """Small, timestep-dependent and mixing across the sample (a matmul), like a real denoiser."""

    def __init__(self) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.mix = torch.randn(SHAPE[1], SHAPE[1], generator=gen) * 0.3
        self.proj = torch.randn(COND, SHAPE[1], generator=gen) * 0.3

    def forward(self, x, t, cond):
        t = torch.as_tensor(t, dtype=torch.float32).reshape(-1).expand(x.shape[0])
        return torch.tanh(x @ self.mix + (cond @ self.proj)[:, None, :] + 0.01 * t[:, None, None]) * 0.8


def _conditions(n: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    return [torch.randn(1, COND, generator=gen) for _ in range(n)]


def _alone(sampler, denoiser, steps, conditions, seeds=None):
    seeds = seeds or range(len(steps))
    return [
        sampler.sample(denoiser, (1, *SHAPE), n, condition=c, generator=torch.Generator().manual_seed(s))
        for n, c, s in zip(steps, conditions, seeds, strict=True)
    ]


def _batched(kernel, denoiser, steps, conditions, max_batch=None):
    batch = ContinuousBatch(denoiser, kernel, SHAPE, max_batch)
    requests = [
        (c, n, torch.Generator().manual_seed(i)) for i, (n, c) in enumerate(zip(steps, conditions, strict=True))
    ]
    return batch.run(requests), batch


DDIM_CONFIGS = [
    dict(prediction_type="epsilon", clip_sample=True, beta_schedule="squaredcos_cap_v2"),
    dict(prediction_type="epsilon", clip_sample=False, beta_schedule="linear"),
    dict(prediction_type="sample", clip_sample=True, beta_schedule="squaredcos_cap_v2"),
    dict(prediction_type="v_prediction", clip_sample=False, beta_schedule="scaled_linear"),
    dict(prediction_type="epsilon", clip_sample=True, timestep_spacing="trailing", set_alpha_to_one=False),
    dict(prediction_type="epsilon", clip_sample=True, timestep_spacing="linspace", steps_offset=1),
]


@pytest.mark.parametrize("config", DDIM_CONFIGS)
def test_ddim_batched_at_mixed_steps_matches_diffusers_alone(config):
    scheduler = make_scheduler("ddim", num_train_timesteps=100, **config)
    sampler = DiffusersSampler(scheduler)
    denoiser, conditions = ToyDenoiser(), _conditions(len(MIXED))
    steps = MIXED if config.get("timestep_spacing") != "linspace" else [16, 3, 7, 10, 2, 5, 9, 4]
    reference = _alone(sampler, denoiser, steps, conditions)
    kernel = DDIMKernel(sampler.scheduler_config)
    batched, batch = _batched(kernel, denoiser, steps, conditions)
    for got, want in zip(batched, reference, strict=True):
        assert (got - want).abs().max() <= 1e-5
    assert batch.calls == max(steps)  # one denoiser call per iteration, not per sample
    # alone, the kernel's arithmetic is diffusers' operation for operation: bit for bit
    for i in (0, 1, 4):
        alone, _ = _batched(kernel, denoiser, [steps[i]], [conditions[i]])
        assert torch.equal(alone[0], _alone(sampler, denoiser, [steps[i]], [conditions[i]], seeds=[0])[0])


def test_flow_euler_batched_at_mixed_steps_matches_the_flow_sampler_alone():
    def velocity(x, t, cond):
        # depends on each sample's own time, so a wrong per-sample t would show
        return torch.sin(3 * x + (cond @ torch.ones(COND, SHAPE[1]))[:, None, :] * 0.1) * t[:, None, None]

    sampler, conditions = FlowMatchingSampler(), _conditions(len(MIXED))
    reference = _alone(sampler, velocity, MIXED, conditions)
    batched, _ = _batched(FlowEulerKernel(), velocity, MIXED, conditions)
    for got, want in zip(batched, reference, strict=True):
        assert (got - want).abs().max() <= 1e-5
    alone, _ = _batched(FlowEulerKernel(), velocity, [7], [conditions[4]])
    assert torch.equal(alone[0], _alone(sampler, velocity, [7], [conditions[4]], seeds=[0])[0])


class TimeScaled:
    """A flow objective's sampler: an Euler integrator over the denoiser called at t * 1000."""

    def __init__(self) -> None:
        self.integrator = FlowMatchingSampler()

    @staticmethod
    def velocity(denoiser):
        return lambda x, t, cond: denoiser(x, t * 1000.0, cond)

    def sample(self, denoiser, shape, num_steps, **kwargs):
        return self.integrator.sample(self.velocity(denoiser), shape, num_steps, **kwargs)


def test_a_sampler_wrapping_an_integrator_batches_as_its_integrator():
    def denoiser(x, t, cond):
        return torch.cos(x + (cond @ torch.ones(COND, SHAPE[1]))[:, None, :] * 0.1) * (t[:, None, None] / 1000.0)

    sampler, conditions = TimeScaled(), _conditions(len(MIXED))
    kernel, wrapped = batching_for(sampler, denoiser, torch.float32)
    assert isinstance(kernel, FlowEulerKernel)
    batched, _ = _batched(kernel, wrapped, MIXED, conditions)
    for got, want in zip(batched, _alone(sampler, denoiser, MIXED, conditions), strict=True):
        assert (got - want).abs().max() <= 1e-5


@pytest.mark.parametrize("name", ["dpm", "ddpm"])
def test_per_sample_schedulers_batch_the_denoiser_for_dpm_and_ddpm(name):
    from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
    from fasa.policies.diffusion_policy.objective import DDPMObjective

    # the policy's own schedulers: DPM-Solver++ with its x0 thresholding, DDPM with variance noise
    objective = DDPMObjective(DiffusionPolicyConfig(obs_dim=42, act_dim=SHAPE[1]))
    sampler = objective.sampler(name)
    kernel = kernel_for(sampler)
    assert isinstance(kernel, SchedulerKernel)
    denoiser, conditions = ToyDenoiser(), _conditions(len(MIXED))
    reference = _alone(sampler, denoiser, MIXED, conditions)
    batched, batch = _batched(kernel, denoiser, MIXED, conditions)
    for got, want in zip(batched, reference, strict=True):
        assert (got - want).abs().max() <= 1e-5
    assert batch.calls == max(MIXED)


def test_kernel_for_picks_the_vectorized_kernels():
    ddim = DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100))
    thresholded = DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100, thresholding=True))
    assert isinstance(kernel_for(ddim), DDIMKernel)
    assert isinstance(kernel_for(thresholded), SchedulerKernel)
    assert isinstance(kernel_for(FlowMatchingSampler()), FlowEulerKernel)
    with pytest.raises(TypeError):
        kernel_for(object())


class Spy:
    """Records what every denoiser call saw."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def __call__(self, x, t, cond):
        self.calls.append((x.shape[0], t.tolist()))
        return self.inner(x, t, cond)


def test_each_sample_runs_at_its_own_timestep_and_leaves_when_its_schedule_ends():
    sampler = DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100))
    kernel = DDIMKernel(sampler.scheduler_config)
    spy = Spy(ToyDenoiser())
    batch = ContinuousBatch(spy, kernel, SHAPE)
    a, b = _conditions(2)
    long = batch.add(a, 8, torch.Generator().manual_seed(0))
    short = batch.add(b, 2, torch.Generator().manual_seed(1))
    assert batch.iterate() == []
    assert batch.iterate() == [short]  # done after its 2 steps; the other goes on
    assert spy.calls[0] == (2, [kernel.schedule(8)[0], kernel.schedule(2)[0]])
    assert spy.calls[1] == (2, [kernel.schedule(8)[1], kernel.schedule(2)[1]])
    # a sample added now joins at the next iteration, at its own first timestep
    late = batch.add(b, 3, torch.Generator().manual_seed(2))
    batch.iterate()
    assert spy.calls[2] == (2, [kernel.schedule(8)[2], kernel.schedule(3)[0]])
    while batch.lanes:
        batch.iterate()
    assert len(spy.calls) == 8 and long.batch_sizes == [2, 2, 2, 2, 2, 1, 1, 1] and late.batch_sizes == [2, 2, 2]
    # and the late sample is what it would be alone
    alone = sampler.sample(spy.inner, (1, *SHAPE), 3, condition=b, generator=torch.Generator().manual_seed(2))
    assert (late.sample - alone).abs().max() <= 1e-5


def test_max_batch_bounds_the_batch():
    kernel = DDIMKernel(DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100)).scheduler_config)
    batch = ContinuousBatch(ToyDenoiser(), kernel, SHAPE, max_batch=1)
    batch.add(_conditions(1)[0], 4)
    assert batch.room == 0
    with pytest.raises(RuntimeError, match="full"):
        batch.add(_conditions(1)[0], 4)
    with pytest.raises(ValueError, match="max_batch"):
        ContinuousBatch(ToyDenoiser(), kernel, SHAPE, max_batch=0)


def test_bad_step_counts_are_refused():
    kernel = DDIMKernel(DiffusersSampler(make_scheduler("ddim", num_train_timesteps=10)).scheduler_config)
    batch = ContinuousBatch(ToyDenoiser(), kernel, SHAPE)
    for steps in (0, 11, 2.0):
        with pytest.raises(ValueError):
            batch.add(_conditions(1)[0], steps)
    assert not batch.lanes


def _worker(max_batch=None, denoiser=None):
    kernel = DDIMKernel(DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100)).scheduler_config)
    return BatchWorker(ContinuousBatch(denoiser or ToyDenoiser(), kernel, SHAPE, max_batch))


def _job(condition, steps, seed, gate=None):
    def prepare():
        if gate is not None:
            gate.wait(10)
        return SampleRequest(condition, steps, torch.Generator().manual_seed(seed)), {"steps": steps}

    return prepare


def test_the_worker_batches_jobs_that_arrive_while_others_denoise():
    sampler = DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100))
    worker = _worker()
    try:
        gate = threading.Event()
        conditions = _conditions(4)
        # the first job holds the worker in its prepare until the others are queued: all four meet
        jobs = [worker.submit(_job(conditions[0], 16, 0, gate))]
        jobs += [
            worker.submit(_job(c, n, i + 1)) for i, (c, n) in enumerate(zip(conditions[1:], [3, 9, 16], strict=True))
        ]
        gate.set()
        results = [job.future.result(timeout=30) for job in jobs]
        reference = _alone(sampler, worker.batch.denoiser, [16, 3, 9, 16], conditions)
        for result, want in zip(results, reference, strict=True):
            assert (result.sample - want).abs().max() <= 1e-5
        assert results[0].batch_sizes[:3] == [4, 4, 4] and results[1].batch_sizes == [4, 4, 4]
        assert results[2].context == {"steps": 9} and results[0].queue_ms >= 0 and results[0].denoise_ms > 0
    finally:
        worker.close()


def test_with_max_batch_1_jobs_run_one_at_a_time():
    worker = _worker(max_batch=1)
    try:
        jobs = [worker.submit(_job(c, n, i)) for i, (c, n) in enumerate(zip(_conditions(3), [5, 2, 4], strict=True))]
        results = [job.future.result(timeout=30) for job in jobs]
        assert all(set(r.batch_sizes) == {1} for r in results)
    finally:
        worker.close()


def test_a_failing_job_fails_alone():
    worker = _worker()
    try:

        def broken():
            raise ValueError("bad observation")

        gate = threading.Event()
        conditions = _conditions(2)
        first = worker.submit(_job(conditions[0], 16, 0, gate))
        bad = worker.submit(broken)
        good = worker.submit(_job(conditions[1], 4, 2))
        gate.set()
        with pytest.raises(ValueError, match="bad observation"):
            bad.future.result(timeout=30)
        assert good.future.result(timeout=30).sample.shape == (1, *SHAPE)
        assert first.future.result(timeout=30).sample.shape == (1, *SHAPE)
    finally:
        worker.close()


def test_a_job_abandoned_before_it_is_admitted_never_runs():
    worker = _worker()
    try:
        gate = threading.Event()
        first = worker.submit(_job(_conditions(1)[0], 4, 0, gate))
        ran = []
        dropped = worker.submit(lambda: ran.append(1) or (SampleRequest(_conditions(1)[0], 4), {}))
        dropped.abandon()
        gate.set()
        assert first.future.result(timeout=30).sample.shape == (1, *SHAPE)
        assert dropped.future.cancelled() and ran == []
    finally:
        worker.close()


def test_a_job_abandoned_mid_denoising_leaves_the_batch_at_the_next_iteration():
    toy, calls = ToyDenoiser(), []
    reached, resume = threading.Event(), threading.Event()

    def pausing(x, t, cond):
        calls.append(x.shape[0])
        if len(calls) == 2:
            reached.set()
            resume.wait(30)
        return toy(x, t, cond)

    worker = _worker(denoiser=pausing)
    try:
        job = worker.submit(_job(_conditions(1)[0], 16, 0))
        assert reached.wait(30)
        job.abandon()  # while its second denoiser call runs
        resume.set()
        with pytest.raises(Abandoned):
            job.future.result(timeout=30)
        assert calls == [1, 1] and not worker.batch.lanes  # dropped after 2 of its 16 steps
    finally:
        worker.close()


def test_a_denoiser_failure_fails_the_batch_and_the_worker_goes_on():
    calls = {"n": 0}
    toy = ToyDenoiser()

    def flaky(x, t, cond):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("out of memory")
        return toy(x, t, cond)

    worker = _worker(denoiser=flaky)
    try:
        with pytest.raises(RuntimeError, match="out of memory"):
            worker.submit(_job(_conditions(1)[0], 4, 0)).future.result(timeout=30)
        assert worker.submit(_job(_conditions(1)[0], 4, 0)).future.result(timeout=30).sample.shape == (1, *SHAPE)
    finally:
        worker.close()


@pytest.fixture(scope="module")
def policy():
    from fasa.policies.diffusion_policy import DiffusionPolicy

    policy = DiffusionPolicy.load(POLICY)
    policy.use_sampler("ddim", 16)
    return policy.trace_for_inference()


@pytest.mark.slow
def test_the_shipped_policy_batched_at_mixed_steps_matches_generate_alone(policy):

    c = policy.config
    steps = [16, 2, 5, 16, 9, 1]
    gen = torch.Generator().manual_seed(3)
    states = [torch.randn(c.obs_horizon, c.obs_dim, generator=gen).numpy() for _ in steps]
    encodings = [policy.encode(s) for s in states]
    reference = [
        policy.generate(e, n, torch.Generator().manual_seed(100 + i))
        for i, (e, n) in enumerate(zip(encodings, steps, strict=True))
    ]
    batch = ContinuousBatch(policy._traced, kernel_for(policy.sampler), (c.pred_horizon, c.act_dim))
    samples = batch.run(
        [
            (e.condition, n, torch.Generator().manual_seed(100 + i))
            for i, (e, n) in enumerate(zip(encodings, steps, strict=True))
        ]
    )
    for sample, want in zip(samples, reference, strict=True):
        got = policy.chunk_actions(sample)
        assert got.shape == want.shape == (c.act_horizon, c.act_dim)
        assert abs(got - want).max() <= 1e-5
    # alone: bit for bit policy.generate
    lone = ContinuousBatch(policy._traced, kernel_for(policy.sampler), (c.pred_horizon, c.act_dim))
    sample = lone.run([(encodings[2].condition, 5, torch.Generator().manual_seed(102))])[0]
    assert (policy.chunk_actions(sample) == reference[2]).all()


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["onnxruntime", "auto"])
def test_the_batcher_runs_the_engine_and_samples_what_generate_does(policy, engine, tmp_path, monkeypatch):
    """use_engine points the batch at the engine; mixed step counts batched agree with torch's generate alone."""
    from fasa.policies.diffusion_policy import DiffusionPolicy
    from fasa.serve.batching import use_engine

    monkeypatch.setenv("FASA_CACHE_DIR", str(tmp_path))
    served = DiffusionPolicy.load(POLICY)
    served.use_sampler("ddim", 16)
    c = served.config
    batch = ContinuousBatch(served.denoiser, kernel_for(served.sampler), (c.pred_horizon, c.act_dim))
    use_engine(batch, served, engine)
    assert served.engine == engine and batch.denoiser is served._engine
    steps = [16, 3, 8, 16, 1]
    gen = torch.Generator().manual_seed(5)
    encodings = [policy.encode(torch.randn(c.obs_horizon, c.obs_dim, generator=gen).numpy()) for _ in steps]
    reference = [
        policy.generate(e, n, torch.Generator().manual_seed(i))
        for i, (e, n) in enumerate(zip(encodings, steps, strict=True))
    ]
    samples = batch.run(
        [
            (e.condition, n, torch.Generator().manual_seed(i))
            for i, (e, n) in enumerate(zip(encodings, steps, strict=True))
        ]
    )
    for sample, want in zip(samples, reference, strict=True):
        assert abs(served.chunk_actions(sample) - want).max() <= 1e-5
    if engine == "auto":  # the batch sizes it ran were measured, each bucket keeping its fastest candidate
        assert set(served._engine.choices) <= {1, 2, 4, 8} and served._engine.choices
    with pytest.raises(RuntimeError, match="in flight"):
        batch.add(encodings[0].condition, 4)
        use_engine(batch, served, "traced")


def _refusal(call) -> str:
    with pytest.raises(ValueError) as error:
        call()
    return str(error.value)


@pytest.mark.parametrize("name", ["ddim", "ddpm", "dpm", "flow"])
def test_the_batcher_refuses_what_the_sampler_refuses_in_the_same_words(name):
    """One check (fasa.sampling.schedule) for a request alone and for a lane: same counts, same messages."""
    if name == "flow":
        sampler, bad = FlowMatchingSampler(), (0, -2, 2.0, True, "3")
    else:
        sampler, bad = DiffusersSampler(make_scheduler(name, num_train_timesteps=10)), (0, -2, 2.0, True, "3", 11)
    batch = ContinuousBatch(ToyDenoiser(), kernel_for(sampler), SHAPE)
    condition = _conditions(1)[0]
    for steps in bad:
        alone = _refusal(lambda steps=steps: sampler.sample(ToyDenoiser(), (1, *SHAPE), steps, condition=condition))
        assert _refusal(lambda steps=steps: batch.add(condition, steps)) == alone
        assert "num_steps" in alone
    assert not batch.lanes
    batch.add(condition, 2)  # a good count joins, and a cached schedule lets no look-alike count through
    for steps in (2.0, True):
        with pytest.raises(ValueError, match="num_steps must be an int"):
            batch.add(condition, steps)


def test_a_schedule_that_repeats_timesteps_is_refused_alone_and_batched():
    sampler = DiffusersSampler(make_scheduler("dpm", num_train_timesteps=100, timestep_spacing="linspace"))
    batch = ContinuousBatch(ToyDenoiser(), kernel_for(sampler), SHAPE)
    alone = _refusal(lambda: sampler.sample(ToyDenoiser(), (1, *SHAPE), 100, condition=_conditions(1)[0]))
    assert "repeats timesteps" in alone
    assert _refusal(lambda: batch.add(_conditions(1)[0], 100)) == alone
