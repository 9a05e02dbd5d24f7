"""Variable-step samplers against plain diffusers loops."""

import threading

import pytest
import torch

from fasa.sampling import DiffusersSampler, FlowMatchingSampler, make_scheduler

SHAPE = (2, 8, 3)
COMMON = {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2"}


def scheduler_config(name, prediction_type):
    config = dict(COMMON, prediction_type=prediction_type)
    if name != "dpm":
        config["clip_sample"] = True
    return config


class TinyDenoiser(torch.nn.Module):
    """A fixed random network of (x, t): stands in for a trained model with nontrivial outputs."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))
        self.calls = 0

    def forward(self, x, t, condition=None):
        self.calls += 1
        t = torch.as_tensor(t, dtype=x.dtype)
        t = (t.view(-1, 1, 1) if t.ndim == 1 else t).expand(*x.shape[:-1], 1) / 100
        return self.net(torch.cat([x, t], dim=-1))


def plain_loop(name, prediction_type, model, num_steps, seed):
    scheduler = make_scheduler(name, **scheduler_config(name, prediction_type))
    generator = torch.Generator().manual_seed(seed)
    scheduler.set_timesteps(num_steps)
    x = torch.randn(SHAPE, generator=generator) * scheduler.init_noise_sigma
    for t in scheduler.timesteps:
        x = scheduler.step(model(scheduler.scale_model_input(x, t), t), t, x, generator=generator).prev_sample
    return x


@pytest.mark.parametrize("name", ["ddpm", "ddim", "dpm"])
@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("num_steps", [1, 7, 100])
def test_matches_plain_diffusers_loop_with_exactly_n_calls(name, prediction_type, num_steps):
    model = TinyDenoiser()
    sampler = DiffusersSampler(make_scheduler(name, **scheduler_config(name, prediction_type)))
    with torch.no_grad():
        expected = plain_loop(name, prediction_type, model, num_steps, seed=3)
    model.calls = 0
    got = sampler.sample(model, SHAPE, num_steps, generator=torch.Generator().manual_seed(3))
    assert model.calls == num_steps
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(got, torch.zeros_like(got))


@pytest.mark.parametrize("name", ["ddpm", "ddim", "dpm"])
def test_changing_steps_between_calls_gives_each_call_its_own_result(name):
    model = TinyDenoiser()
    sampler = DiffusersSampler(make_scheduler(name, **scheduler_config(name, "epsilon")))
    alone = {
        n: DiffusersSampler(make_scheduler(name, **scheduler_config(name, "epsilon"))).sample(
            model, SHAPE, n, generator=torch.Generator().manual_seed(n)
        )
        for n in (5, 20, 3)
    }
    for n in (20, 5, 3, 20, 5):
        got = sampler.sample(model, SHAPE, n, generator=torch.Generator().manual_seed(n))
        torch.testing.assert_close(got, alone[n])


def test_different_step_counts_give_different_samples():
    model = TinyDenoiser()
    sampler = DiffusersSampler(make_scheduler("ddim", **scheduler_config("ddim", "epsilon")))
    a = sampler.sample(model, SHAPE, 5, generator=torch.Generator().manual_seed(0))
    b = sampler.sample(model, SHAPE, 50, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(a, b)


def test_threads_get_private_schedulers():
    model = TinyDenoiser()
    sampler = DiffusersSampler(make_scheduler("dpm", **scheduler_config("dpm", "epsilon")))
    expected = {n: sampler.sample(model, SHAPE, n, generator=torch.Generator().manual_seed(n)) for n in (4, 9)}
    results, errors = {}, []

    def worker(n):
        try:
            for _ in range(5):
                results[n] = sampler.sample(model, SHAPE, n, generator=torch.Generator().manual_seed(n))
        except Exception as error:  # surfaced below
            errors.append(error)

    threads = [threading.Thread(target=worker, args=(n,)) for n in (4, 9)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for n in (4, 9):
        torch.testing.assert_close(results[n], expected[n])


def test_rejects_bad_step_counts_and_schedulers():
    sampler = DiffusersSampler(make_scheduler("ddpm", **COMMON))
    with pytest.raises(ValueError, match="num_steps"):
        sampler.sample(TinyDenoiser(), SHAPE, 0)
    with pytest.raises(ValueError, match="exceeds"):
        sampler.sample(TinyDenoiser(), SHAPE, 101)
    with pytest.raises(ValueError, match="unknown scheduler"):
        make_scheduler("euler")
    with pytest.raises(TypeError):
        DiffusersSampler(object())


def test_flow_matching_euler_integrates_exactly_for_a_constant_field():
    # For x_t = t * noise + (1 - t) * target the exact velocity is (x_t - target) / t;
    # Euler from t = 1 to 0 with any number of steps lands on the target.
    target = torch.full(SHAPE, 0.25)
    calls = []

    def velocity(x, t, condition):
        calls.append(t[0].item())
        return (x - target) / t.view(-1, 1, 1)

    sampler = FlowMatchingSampler()
    for n in (1, 4, 10):
        calls.clear()
        out = sampler.sample(velocity, SHAPE, n, generator=torch.Generator().manual_seed(0))
        assert len(calls) == n and calls[0] == 1.0
        torch.testing.assert_close(out, target)


def test_flow_matching_matches_a_hand_loop():
    model = TinyDenoiser()
    got = FlowMatchingSampler().sample(model, SHAPE, 6, generator=torch.Generator().manual_seed(1))
    x = torch.randn(SHAPE, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        for i in range(6):
            t = 1 - i / 6
            x = x - model(x, torch.full((2,), t)) / 6
    torch.testing.assert_close(got, x, rtol=1e-5, atol=1e-6)


def test_repeated_timesteps_are_refused_not_turned_into_nan():
    scheduler = make_scheduler("dpm", timestep_spacing="linspace", **COMMON)
    with pytest.raises(ValueError, match="repeats timesteps"):
        DiffusersSampler(scheduler).sample(TinyDenoiser(), SHAPE, 100)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.equal(a.isnan(), b.isnan()) and torch.equal(torch.nan_to_num(a), torch.nan_to_num(b))


@pytest.mark.slow
@pytest.mark.parametrize("bound", [1.0, 0.5, 1.5, 3.0])
@pytest.mark.parametrize("ratio", [0.995, 0.9, 0.5])
def test_thresholding_without_quantile_equals_diffusers_bit_for_bit(bound, ratio):
    """DPM-Solver++'s dynamic thresholding without torch.quantile: diffusers' result, NaN and inf included."""
    from diffusers import DPMSolverMultistepScheduler

    from fasa.sampling import fast_threshold_dpm_class

    config = dict(num_train_timesteps=100, thresholding=True, sample_max_value=bound, dynamic_thresholding_ratio=ratio)
    theirs, ours = DPMSolverMultistepScheduler(**config), fast_threshold_dpm_class()(**config)
    gen = torch.Generator().manual_seed(0)
    for trial in range(150):
        batch, horizon, dims = 1 + trial % 4, (16, 8, 32)[trial % 3], (4, 7, 2)[trial % 3]
        x0 = torch.randn(batch, horizon, dims, generator=gen) * (0.2 + 3 * float(torch.rand(1, generator=gen)))
        if trial % 7 == 0:
            x0[0, 1, 0] = float("nan")  # diffusers' quantile is NaN: the whole sample turns NaN
        if trial % 5 == 0:
            x0[-1, 2, 1] = float("inf")  # an infinity reaches the interpolated order statistics
        if trial % 11 == 0:
            x0[-1, 3, 1] = float("-inf")
        if trial % 13 == 0:
            x0[0] = x0[0].round()  # ties between order statistics
        if trial % 17 == 0:
            x0 = x0.double()
        assert _same(ours._threshold_sample(x0.clone()), theirs._threshold_sample(x0.clone())), trial
    assert type(make_scheduler("dpm", **config)) is fast_threshold_dpm_class()
    assert type(make_scheduler("dpm")) is DPMSolverMultistepScheduler  # no thresholding: diffusers' own


@pytest.mark.parametrize("num_steps", [1, 2, 5, 10])
def test_thresholded_dpm_sampling_equals_diffusers_own_scheduler(num_steps):
    from diffusers import DPMSolverMultistepScheduler

    config = dict(
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        thresholding=True,
        sample_max_value=1.0,
        timestep_spacing="trailing",
    )
    ours = DiffusersSampler(make_scheduler("dpm", **config))
    theirs = DiffusersSampler(DPMSolverMultistepScheduler(**config))
    assert ours.scheduler_class is not theirs.scheduler_class

    def denoiser(x, t, c):
        return torch.sin(3 * x + 0.01 * torch.as_tensor(t, dtype=torch.float32)) * 1.5

    samples = [
        sampler.sample(denoiser, (2, 16, 4), num_steps, generator=torch.Generator().manual_seed(7))
        for sampler in (ours, theirs)
    ]
    assert torch.equal(samples[0], samples[1])


def test_a_cpu_generator_gives_the_same_noise_on_any_device():
    from fasa.sampling import initial_noise

    device = "cuda" if torch.cuda.is_available() else "meta"
    noise = initial_noise((2, 3), torch.Generator().manual_seed(4), device=device)
    assert noise.device.type == device and noise.shape == (2, 3)
    if device == "cuda":
        assert torch.equal(noise.cpu(), initial_noise((2, 3), torch.Generator().manual_seed(4)))


# -- the per-lane steps of fasa.sampling.ddim and fasa.sampling.euler, against diffusers -------------------------

DDIM_CONFIGS = [
    dict(prediction_type="epsilon", clip_sample=True, beta_schedule="squaredcos_cap_v2"),
    dict(prediction_type="epsilon", clip_sample=False, beta_schedule="linear"),
    dict(prediction_type="sample", clip_sample=True, beta_schedule="squaredcos_cap_v2"),
    dict(prediction_type="v_prediction", clip_sample=False, beta_schedule="scaled_linear"),
    dict(prediction_type="epsilon", clip_sample=True, timestep_spacing="trailing", set_alpha_to_one=False),
    dict(prediction_type="epsilon", clip_sample=True, timestep_spacing="linspace", steps_offset=1),
]


@pytest.mark.parametrize("config", DDIM_CONFIGS)
def test_the_ddim_step_per_lane_is_diffusers_step_at_each_lanes_own_timestep_bit_for_bit(config):
    """Lanes at different step counts and positions in one call: each row is DDIMScheduler.step alone on it."""
    from diffusers import DDIMScheduler

    from fasa.sampling.ddim import DDIM

    config = dict(num_train_timesteps=100, **config)
    ddim = DDIM(config)
    gen = torch.Generator().manual_seed(0)
    # (step count, position in its schedule): first, middle and last steps, where the next alpha is the final one
    lanes = [(16, 0), (1, 0), (3, 2), (7, 4), (16, 15), (100, 37), (2, 1), (10, 9)]
    timesteps = [ddim.timesteps(n)[i] for n, i in lanes]
    sample = torch.randn(len(lanes), *SHAPE[1:], generator=gen)
    output = torch.randn(len(lanes), *SHAPE[1:], generator=gen) * 1.7
    got = ddim.step(output, timesteps, sample, [n for n, _ in lanes])
    for row, ((n, _), t) in enumerate(zip(lanes, timesteps, strict=True)):
        scheduler = DDIMScheduler(**config)
        scheduler.set_timesteps(n)
        assert t == scheduler.timesteps.tolist()[lanes[row][1]]
        want = scheduler.step(output[row : row + 1], scheduler.timesteps[lanes[row][1]], sample[row : row + 1])
        assert torch.equal(got.prev_sample[row : row + 1], want.prev_sample), (row, n)
        assert torch.equal(got.pred_original_sample[row : row + 1], want.pred_original_sample), (row, n)
    # one timestep for the whole batch (the per-request sampler's call) is the same step
    shared = ddim.step(output, timesteps[3], sample, 7)
    assert torch.equal(shared.prev_sample[3], got.prev_sample[3])


@pytest.mark.parametrize("config", DDIM_CONFIGS)
@pytest.mark.parametrize("num_steps", [1, 7, 100])
def test_the_ddim_sampler_is_a_plain_diffusers_loop_bit_for_bit(config, num_steps):
    """DiffusersSampler steps a plain DDIMScheduler with fasa.sampling.ddim: diffusers' numbers, not just close."""
    from diffusers import DDIMScheduler

    config = dict(num_train_timesteps=100, **config)
    sampler = DiffusersSampler(DDIMScheduler(**config))
    assert sampler.ddim is not None
    model = TinyDenoiser()
    scheduler = DDIMScheduler(**config)
    scheduler.set_timesteps(num_steps)
    x = torch.randn(SHAPE, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        for t in scheduler.timesteps:
            x = scheduler.step(model(x, t), t, x).prev_sample
    model.calls = 0
    got = sampler.sample(model, SHAPE, num_steps, generator=torch.Generator().manual_seed(5))
    assert model.calls == num_steps and torch.equal(got, x)
    # the probe's two x0 are diffusers' too
    scheduler.set_timesteps(num_steps)
    if num_steps >= 2:
        noise = torch.randn(SHAPE, generator=torch.Generator().manual_seed(6))
        first, second = sampler.probe(model, noise, num_steps)
        with torch.no_grad():
            step = scheduler.step(model(noise, scheduler.timesteps[0]), scheduler.timesteps[0], noise)
            again = scheduler.step(
                model(step.prev_sample, scheduler.timesteps[1]), scheduler.timesteps[1], step.prev_sample
            )
        assert torch.equal(first, step.pred_original_sample) and torch.equal(second, again.pred_original_sample)


def test_a_thresholded_ddim_keeps_diffusers_own_scheduler():
    assert DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100, thresholding=True)).ddim is None
    assert DiffusersSampler(make_scheduler("dpm", num_train_timesteps=100)).ddim is None


def test_the_euler_step_per_lane_is_the_lone_step_of_each_lane_bit_for_bit():
    from fasa.sampling import euler

    gen = torch.Generator().manual_seed(2)
    steps = [1, 3, 7, 16, 100, 6]
    sample = torch.randn(len(steps), *SHAPE[1:], generator=gen)
    velocity = torch.randn(len(steps), *SHAPE[1:], generator=gen)
    got = euler.step(sample, velocity, steps)
    for row, n in enumerate(steps):
        assert torch.equal(got[row : row + 1], euler.step(sample[row : row + 1], velocity[row : row + 1], n))
    assert euler.timesteps(4) == [1.0, 0.75, 0.5, 0.25]


@pytest.mark.parametrize("num_steps", [1, 4, 10, 32])
def test_flow_matching_is_diffusers_flow_match_euler_on_the_same_times(num_steps):
    """diffusers' FlowMatchEulerDiscreteScheduler given our times as its sigmas takes the same steps: equal up to
    the rounding of its float32 sigma_next - sigma against our -1/N."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    from fasa.sampling import euler

    model = TinyDenoiser()
    got = FlowMatchingSampler().sample(model, SHAPE, num_steps, generator=torch.Generator().manual_seed(8))
    scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=100)
    scheduler.set_timesteps(sigmas=euler.timesteps(num_steps))
    x = torch.randn(SHAPE, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        for t in scheduler.timesteps:
            x = scheduler.step(model(x, torch.full((SHAPE[0],), float(t) / 100)), t, x).prev_sample
    torch.testing.assert_close(got, x, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(got, torch.randn(SHAPE, generator=torch.Generator().manual_seed(8)))
