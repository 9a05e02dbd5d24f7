"""Forward-only inpainting (fasa.sampling.inpainting) in every sampler, and RTC's soft mask (fasa.request)."""

import numpy as np
import pytest
import torch

from fasa.request import Guide, check_timing, delay_limit, rtc_weights, timing_fields
from fasa.sampling import DiffusersSampler, FlowMatchingSampler, make_scheduler
from fasa.sampling import euler as euler_math
from fasa.sampling.inpainting import inpainting

SHAPE = (2, 12, 3)
COMMON = {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2"}


class TinyDenoiser(torch.nn.Module):
    """A fixed random network of (x, t): a denoiser with nontrivial outputs."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))

    def forward(self, x, t, condition=None):
        t = torch.as_tensor(t, dtype=x.dtype)
        t = (t.view(-1, 1, 1) if t.ndim == 1 else t).expand(*x.shape[:-1], 1) / 100
        return self.net(torch.cat([x, t], dim=-1))


def diffusion_sampler(name, prediction_type="epsilon", thresholded=False):
    config = dict(COMMON, prediction_type=prediction_type)
    if name != "dpm":
        config["clip_sample"] = True
    if thresholded:
        config.update(thresholding=True, sample_max_value=1.0)
    return DiffusersSampler(make_scheduler(name, **config))


SAMPLERS = {
    "ddpm": lambda: diffusion_sampler("ddpm"),
    "ddim": lambda: diffusion_sampler("ddim"),
    "ddim-sample": lambda: diffusion_sampler("ddim", "sample"),
    "ddim-diffusers": lambda: diffusion_sampler("ddim", thresholded=True),  # diffusers' own DDIMScheduler steps
    "dpm": lambda: diffusion_sampler("dpm"),
    "dpm-thresholded": lambda: diffusion_sampler("dpm", "sample", thresholded=True),
    "euler": FlowMatchingSampler,
}


def _target(seed=5):
    return torch.rand((1, *SHAPE[1:]), generator=torch.Generator().manual_seed(seed)) * 1.6 - 0.8


def _sample(name, num_steps=7, seed=3, **kwargs):
    sampler = SAMPLERS[name]()
    return sampler.sample(TinyDenoiser(), SHAPE, num_steps, generator=torch.Generator().manual_seed(seed), **kwargs)


@pytest.mark.parametrize("name", list(SAMPLERS))
@pytest.mark.parametrize("num_steps", [1, 7])
def test_the_hard_prefix_comes_out_as_the_target_in_every_sampler(name, num_steps):
    target = _target()
    delay = 4
    mask = torch.tensor(rtc_weights(9, delay).tolist() + [0.0] * (SHAPE[1] - 9), dtype=torch.float32)
    free = _sample(name, num_steps)
    got = _sample(name, num_steps, prefix=target, mask=mask)
    assert got.shape == SHAPE
    torch.testing.assert_close(got[:, :delay], target[:, :delay].expand(SHAPE[0], -1, -1), rtol=0, atol=1e-6)
    assert not torch.allclose(free[:, :delay], target[:, :delay].expand(SHAPE[0], -1, -1), atol=1e-2)
    # the soft part is pulled toward the target: nearer than the free sample, and not frozen to it
    soft = slice(delay, 8)
    assert (got[:, soft] - target[:, soft]).abs().mean() < (free[:, soft] - target[:, soft]).abs().mean()
    assert not torch.allclose(got[:, soft], target[:, soft].expand(SHAPE[0], -1, -1), atol=1e-4)


@pytest.mark.parametrize("name", list(SAMPLERS))
def test_no_prefix_and_a_zero_mask_sample_as_today_bit_for_bit(name):
    free = _sample(name)
    assert torch.equal(free, _sample(name, prefix=None, mask=None))
    assert torch.equal(free, _sample(name, prefix=_target(), mask=torch.zeros(SHAPE[1])))


@pytest.mark.parametrize("name", ["ddim", "ddim-sample", "ddim-diffusers", "dpm", "dpm-thresholded"])
def test_each_level_is_where_the_samplers_own_step_puts_a_sample_on_the_path(name):
    """With the clean chunk known (a denoiser predicting it), a sample at a_i y + s_i eps is stepped by the
    sampler's own arithmetic to a_{i+1} y + s_{i+1} eps: the levels the known part is noised to are the sampler's."""
    sampler = SAMPLERS[name]()
    y, eps = _target() * 0.9, torch.randn((1, *SHAPE[1:]), generator=torch.Generator().manual_seed(1))
    run = sampler._run(7, "cpu")
    levels = run.levels()
    assert len(levels) == 8 and float(levels[-1][0]) == pytest.approx(1.0) and float(levels[-1][1]) == 0.0
    prediction = sampler.scheduler_config["prediction_type"]
    for i in range(len(run.timesteps)):
        (a, s), (a_next, s_next) = levels[i], levels[i + 1]
        x = (a * y + s * eps).float()
        output = y if prediction == "sample" else eps
        stepped, _ = run.step(output, i, x, None)
        torch.testing.assert_close(stepped, (a_next * y + s_next * eps).float(), rtol=1e-4, atol=1e-5)


def test_the_euler_level_is_the_straight_path():
    y, eps = _target(), torch.randn((1, *SHAPE[1:]), generator=torch.Generator().manual_seed(1))
    times = euler_math.timesteps(5) + [0.0]
    for t, t_next in zip(times, times[1:], strict=False):
        x = t * eps + (1 - t) * y
        torch.testing.assert_close(euler_math.step(x, eps - y, 5), t_next * eps + (1 - t_next) * y)


def test_bad_prefixes_and_masks_are_refused():
    noise = torch.zeros(SHAPE)
    with pytest.raises(ValueError, match="both prefix and mask"):
        inpainting(torch.zeros(SHAPE), None, noise)
    with pytest.raises(ValueError, match="sample's shape"):
        inpainting(torch.zeros((1, 5, 3)), torch.zeros(SHAPE[1]), noise)
    with pytest.raises(ValueError, match="one weight per index"):
        inpainting(torch.zeros(SHAPE), torch.zeros(5), noise)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        inpainting(torch.zeros(SHAPE), torch.full((SHAPE[1],), 1.5), noise)


@pytest.mark.parametrize(("overlap", "delay"), [(7, 0), (7, 1), (7, 4), (7, 7), (12, 3)])
def test_rtc_weights_freeze_the_delay_and_decay_over_the_overlap(overlap, delay):
    weights = rtc_weights(overlap, delay)
    assert weights.shape == (overlap,)
    assert np.all(weights[:delay] == 1.0)
    soft = weights[delay:]
    assert np.all((soft > 0) & (soft < 1))
    assert np.all(np.diff(weights) <= 0) and (len(soft) < 2 or np.all(np.diff(soft) < 0))
    if len(soft):  # RTC's eq. 5 at its first soft index: c = (n - d) / (n - d + 1)
        c = (overlap - delay) / (overlap - delay + 1)
        assert soft[0] == pytest.approx(c * np.expm1(c) / np.expm1(1))
    with pytest.raises(ValueError):
        rtc_weights(3, 4)


def test_the_delay_limit_and_its_one_line_refusals():
    from fasa.errors import UsageError

    assert delay_limit(16, 2, 8) == 7
    check_timing(7, "rtc", 7)
    with pytest.raises(UsageError, match="exceeds the limit 7") as error:
        check_timing(8, "naive", 7, "pred_horizon 16 - (obs_horizon 2 - 1) - act_horizon 8")
    assert "\n" not in str(error.value)
    for delay in (-1, 1.5, True):
        with pytest.raises(UsageError, match="--delay"):
            check_timing(delay, "sync")
    with pytest.raises(UsageError, match="--execution"):
        check_timing(0, "async")
    assert timing_fields(0, "sync") == {}
    assert timing_fields(3, "sync") == {"delay": 3}
    assert timing_fields(0, "rtc") == {"execution": "rtc"}


def test_a_guide_checks_its_parts():
    assert not Guide(10).inpaints
    assert Guide(10, np.zeros((3, 4)), np.array([1.0, 0.5, 0.0])).inpaints
    assert not Guide(10, np.zeros((3, 4)), np.zeros(3)).inpaints
    for bad in (
        dict(length=0),
        dict(length=2, target=np.zeros((3, 4)), weights=np.ones(3)),
        dict(length=5, target=np.zeros((3, 4))),
        dict(length=5, target=np.zeros((3, 4)), weights=np.ones(2)),
        dict(length=5, target=np.zeros((3, 4)), weights=np.full(3, 2.0)),
    ):
        with pytest.raises(ValueError):
            Guide(**bad)
