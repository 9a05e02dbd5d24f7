"""Samplers whose step count is chosen per call.

A policy's denoising loop normally fixes K steps when the scheduler is built. FASA picks a
new count for every action request, so a sampler here takes ``num_steps`` on each call:

* :class:`DiffusersSampler` runs a diffusers scheduler's reverse process (DDPM, DDIM,
  DPM-Solver++) for an epsilon- or sample-predicting denoiser; DDIM steps with
  :mod:`fasa.sampling.ddim` (diffusers' arithmetic, bit for bit), the others with diffusers'
  own scheduler;
* :class:`FlowMatchingSampler` integrates a flow-matching velocity field with the Euler steps
  of :mod:`fasa.sampling.euler`.

The step math of DDIM and Euler lives in those modules, one file per sampler, written for
samples at their own timesteps: the server's continuous batcher calls the same steps.

Which runtime computes the denoiser call itself (torch, ONNX Runtime, OpenVINO) is
:mod:`fasa.sampling.engines`' business; a sampler only calls it.

diffusers schedulers are stateful (``set_timesteps`` rewrites their timesteps, DPM-Solver
keeps a history of model outputs), so a sampler never shares one scheduler between
callers: each thread gets its own instance, rebuilt from the saved config, and every call
starts with ``set_timesteps``. Calls on one thread are sequential, so that is enough. The
DDIM and Euler steps keep no state.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import torch

from fasa.sampling import ddim, euler, inpainting
from fasa.sampling.schedule import check_steps, set_timesteps

Denoiser = Callable[[torch.Tensor, torch.Tensor, Any], torch.Tensor]
"""``denoiser(noisy_sample, timestep, condition) -> model output`` (epsilon, sample or velocity)."""

SCHEDULER_NAMES = ("ddpm", "ddim", "dpm")


def make_scheduler(name: str, **config: Any):
    """A diffusers scheduler by short name: ``ddpm``, ``ddim`` or ``dpm`` (DPM-Solver++ multistep)."""
    from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

    classes = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler, "dpm": DPMSolverMultistepScheduler}
    if name not in classes:
        raise ValueError(f"unknown scheduler {name!r}; choose one of {SCHEDULER_NAMES}")
    if name == "dpm":
        # diffusers' default "linspace" spacing repeats a timestep at some step counts (e.g.
        # 100 of 100), and DPM-Solver divides by the zero step between them; "trailing" never repeats.
        config.setdefault("timestep_spacing", "trailing")
        if config.get("thresholding"):
            return fast_threshold_dpm_class()(**config)
    return classes[name](**config)


def dynamic_threshold(sample: torch.Tensor, ratio: float, bound: float) -> torch.Tensor:
    """diffusers' dynamic thresholding (``_threshold_sample``) without ``torch.quantile``'s full sort.

    diffusers takes each sample's ``ratio`` quantile of |x0|, clamps it into [1, ``bound``] and
    divides the clamped sample by it. The quantile is a linear interpolation between two order
    statistics just below the top (ranks floor and ceil of ``ratio * (n - 1)``), so a top-k of a few
    values gives the same two numbers, interpolated by the same ``torch.lerp`` in the same dtype.
    Where ``bound`` <= 1 the clamp fixes the divisor at ``bound`` for every finite or infinite
    quantile, and a sample without an infinity needs no order statistic at all: only a NaN, which
    makes the quantile NaN, still decides, and turns the whole sample NaN as in diffusers. Same
    values bit for bit (tests/unit/test_sampling.py checks it against diffusers, NaN and inf included).
    """
    dtype = sample.dtype
    batch, channels, *rest = sample.shape
    if dtype not in (torch.float32, torch.float64):
        sample = sample.float()  # as diffusers: quantile and clamp want float32 or float64
    flat = sample.reshape(batch, -1)
    nan_rows = flat.isnan().any(dim=1)
    if bound <= 1.0 and not bool(flat.isinf().any()):
        quantile = torch.full((batch,), float(bound), dtype=flat.dtype, device=flat.device)
    else:
        n = flat.shape[1]
        rank = torch.tensor(ratio, dtype=flat.dtype, device=flat.device) * (n - 1)
        below, above = int(rank.floor()), int(rank.ceil())
        top = torch.topk(flat.abs(), n - below, dim=1).values  # descending: rank r is column n - 1 - r
        low, high = top[:, n - 1 - below], top[:, n - 1 - above]
        quantile = torch.lerp(low, high, (rank - below).expand_as(low))
    quantile = torch.where(nan_rows, torch.full_like(quantile, float("nan")), quantile)
    s = torch.clamp(quantile, min=1, max=bound).unsqueeze(1)
    flat = torch.clamp(flat, -s, s) / s
    return flat.reshape(batch, channels, *rest).to(dtype)


_FAST_DPM: type | None = None


def fast_threshold_dpm_class() -> type:
    """DPM-Solver++ (diffusers' DPMSolverMultistepScheduler) thresholding with :func:`dynamic_threshold`."""
    global _FAST_DPM
    if _FAST_DPM is None:
        from diffusers import DPMSolverMultistepScheduler

        class FastThresholdDPMSolverMultistepScheduler(DPMSolverMultistepScheduler):
            """DPMSolverMultistepScheduler whose thresholding finds its quantile without a full sort."""

            def _threshold_sample(self, sample: torch.Tensor) -> torch.Tensor:
                config = self.config
                return dynamic_threshold(sample, config.dynamic_thresholding_ratio, config.sample_max_value)

        _FAST_DPM = FastThresholdDPMSolverMultistepScheduler
    return _FAST_DPM


def initial_noise(
    shape: tuple[int, ...],
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The starting sample every sampler draws first from the request's generator.

    A generator on another device than ``device`` (a CPU generator for a GPU policy) draws on its
    own device and the noise is moved: the same seed gives the same noise on every device.
    """
    if generator is not None and generator.device != torch.device(device):
        return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype).to(device)
    return torch.randn(shape, generator=generator, device=device, dtype=dtype)


PROBE_WHY = "the probe needs two evaluations, so "


class DiffusersSampler:
    """Runs a diffusers scheduler's reverse process with a step count chosen per call.

    ``scheduler`` is a built diffusers scheduler whose config (train timesteps, beta
    schedule, ``prediction_type``, clipping) is the policy's; it is used only as a template.
    A plain DDIMScheduler's steps are :mod:`fasa.sampling.ddim`'s (``ddim``, the same numbers);
    any other scheduler (DDPM's variance noise, DPM-Solver++'s history, a thresholded DDIM)
    steps with a private instance of its own class.
    """

    def __init__(self, scheduler) -> None:
        if not hasattr(scheduler, "set_timesteps") or not hasattr(scheduler, "config"):
            raise TypeError(f"DiffusersSampler needs a diffusers scheduler, got {type(scheduler).__name__}")
        self.scheduler_class = type(scheduler)
        self.scheduler_config = dict(scheduler.config)
        self.ddim: ddim.DDIM | None = (
            ddim.DDIM(self.scheduler_config) if ddim.handles(self.scheduler_class, self.scheduler_config) else None
        )
        """The stateless DDIM step of a plain DDIMScheduler (None: diffusers' scheduler steps)."""
        self._local = threading.local()

    @property
    def max_steps(self) -> int:
        return int(self.scheduler_config["num_train_timesteps"])

    def scheduler(self):
        """This thread's private scheduler instance."""
        scheduler = getattr(self._local, "scheduler", None)
        if scheduler is None:
            scheduler = self.scheduler_class.from_config(self.scheduler_config)
            self._local.scheduler = scheduler
        return scheduler

    def _run(
        self, num_steps: int, device: torch.device | str, minimum: int = 1, why: str = ""
    ) -> _DDIMRun | _SchedulerRun:
        """This call's schedule and step, checked: the DDIM step, or this thread's scheduler set to ``num_steps``."""
        check_steps(num_steps, minimum=minimum, maximum=self.max_steps, why=why)
        if self.ddim is not None:
            return _DDIMRun(self.ddim, num_steps, device)
        scheduler = self.scheduler()
        set_timesteps(scheduler, num_steps, device)
        return _SchedulerRun(scheduler)

    @torch.no_grad()
    def sample(
        self,
        denoiser: Denoiser,
        shape: tuple[int, ...],
        num_steps: int,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        noise: torch.Tensor | None = None,
        prefix: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Draw one batch of samples with exactly ``num_steps`` denoiser calls.

        ``noise`` (of ``shape``) is the starting sample; None draws it from ``generator``. ``prefix`` and ``mask``:
        the known part to inpaint and its weights per index (:mod:`fasa.sampling.inpainting`), put back at the
        start and after every step at the level the sample is at; None (both) samples as without them, bit for bit.
        """
        run = self._run(num_steps, device)
        if noise is None:
            noise = initial_noise(shape, generator, device, dtype)
        known = inpainting.inpainting(prefix, mask, noise)
        sample = noise * run.init_noise_sigma
        if known is not None:
            path = inpainting.known_path(known, run.levels(), sample.dtype)
            sample = inpainting.put_back(sample, known, path[0])
        for i, timestep in enumerate(run.timesteps):
            model_output = denoiser(run.scale_model_input(sample, timestep), timestep, condition)
            sample, _ = run.step(model_output, i, sample, generator)
            if known is not None:
                sample = inpainting.put_back(sample, known, path[i + 1])
        return sample

    @torch.no_grad()
    def probe(
        self,
        denoiser: Denoiser,
        noise: torch.Tensor,
        num_steps: int,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The clean chunks (x0) the denoiser predicts at the first two evaluations of a ``num_steps``
        run from ``noise``: the same two calls, on the same inputs, as :meth:`sample` makes first."""
        run = self._run(num_steps, noise.device, minimum=2, why=PROBE_WHY)
        sample = noise * run.init_noise_sigma
        predictions = []
        for i, timestep in enumerate(run.timesteps[:2]):
            model_output = denoiser(run.scale_model_input(sample, timestep), timestep, condition)
            sample, x0 = run.step(model_output, i, sample, generator)
            predictions.append(x0)
        return predictions[0], predictions[1]


class _DDIMRun:
    """A ``num_steps`` DDIM run: :mod:`fasa.sampling.ddim`'s schedule and step."""

    def __init__(self, math: ddim.DDIM, num_steps: int, device: torch.device | str) -> None:
        self.math, self.num_steps = math, num_steps
        self.schedule = math.timesteps(num_steps)
        self.timesteps = torch.tensor(self.schedule, device=device)
        """The denoiser's timesteps: 0-d long tensors on ``device``, as diffusers' ``scheduler.timesteps`` hold."""
        self.init_noise_sigma = math.init_noise_sigma

    @staticmethod
    def scale_model_input(sample: torch.Tensor, timestep: torch.Tensor) -> torch.Tensor:
        return sample  # DDIMScheduler.scale_model_input is the identity

    def step(
        self, model_output: torch.Tensor, index: int, sample: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(next sample, x0) after the step at ``index`` of the schedule (DDIM with eta = 0 draws no noise)."""
        return self.math.step(model_output, self.schedule[index], sample, self.num_steps)

    def levels(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Where the sample lies (:func:`fasa.sampling.inpainting.diffusion_level`) at the start and after each
        step: alpha_bar at the first timestep, then at the timestep each step goes to (the final one last)."""
        first = self.math.alphas_cumprod[self.schedule[0]]
        after = [self.math.alphas(t, self.num_steps)[1] for t in self.schedule]
        return [inpainting.diffusion_level(a) for a in [first, *after]]


class _SchedulerRun:
    """A run of a diffusers scheduler already set to its step count."""

    def __init__(self, scheduler) -> None:
        self.scheduler = scheduler
        self.timesteps = scheduler.timesteps
        self.init_noise_sigma = scheduler.init_noise_sigma
        self.scale_model_input = scheduler.scale_model_input

    def step(
        self, model_output: torch.Tensor, index: int, sample: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(next sample, x0) after the step at ``index``; DDPM draws its variance noise from ``generator``."""
        step = self.scheduler.step(model_output, self.timesteps[index], sample, generator=generator)
        # DDPM and DDIM return their x0; DPM-Solver++ keeps it as the last converted model output
        x0 = getattr(step, "pred_original_sample", None)
        return step.prev_sample, x0 if x0 is not None else self.scheduler.model_outputs[-1]

    def levels(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Where the sample lies at the start and after each step, as the scheduler moves it: DPM-Solver++ along
        its ``sigmas`` (:func:`~fasa.sampling.inpainting.sigma_level`), DDPM and a diffusers DDIM along
        ``alphas_cumprod`` to each step's previous timestep (the clean level after the last)."""
        scheduler = self.scheduler
        if hasattr(scheduler, "sigmas") and hasattr(scheduler, "_sigma_to_alpha_sigma_t"):  # DPM-Solver++
            return [inpainting.sigma_level(sigma) for sigma in scheduler.sigmas.cpu()]
        alphas = scheduler.alphas_cumprod.cpu()
        final = getattr(scheduler, "final_alpha_cumprod", torch.tensor(1.0))  # DDPM's "one"
        levels = [inpainting.diffusion_level(alphas[int(self.timesteps[0])])]
        for t in self.timesteps.tolist():
            if hasattr(scheduler, "previous_timestep"):
                prev = int(scheduler.previous_timestep(t))
            else:  # DDIMScheduler: t - num_train_timesteps // num_inference_steps
                prev = t - scheduler.config.num_train_timesteps // scheduler.num_inference_steps
            levels.append(inpainting.diffusion_level(alphas[prev] if prev >= 0 else final))
        return levels


GUIDANCE = ("inpaint", "autograd")
"""How a flow sampler keeps a known prefix: forward-only inpainting, or RTC's autograd guidance (the reference)."""


class FlowMatchingSampler:
    """Euler integration of a flow-matching velocity field with ``num_steps`` per call.

    Convention (as in pi0 / openpi): x_t = t * noise + (1 - t) * actions, the model predicts
    v = noise - actions, and sampling integrates from t = 1 (noise) to t = 0 (actions); the
    times and the step are :mod:`fasa.sampling.euler`'s.
    """

    @torch.no_grad()
    def sample(
        self,
        velocity: Denoiser,
        shape: tuple[int, ...],
        num_steps: int,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        noise: torch.Tensor | None = None,
        prefix: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        guidance: str = "inpaint",
    ) -> torch.Tensor:
        """Integrate from ``noise`` (None: drawn from ``generator``) with ``num_steps`` Euler steps.

        ``prefix`` and ``mask``: the known part and its weights (:mod:`fasa.sampling.inpainting`), put back after
        every step on the straight path at the step's time, ``(1 - t) * prefix + t * noise`` (at t = 1 that point is
        the noise itself, so the start is left as it is); None (both) integrates as without them, bit for bit.
        ``guidance="autograd"``: RTC's own guidance through the velocity's Jacobian instead
        (:func:`~fasa.sampling.inpainting.rtc_guided_euler`; a torch module differentiable by autograd only).
        """
        times = euler.timesteps(num_steps)
        sample = initial_noise(shape, generator, device, dtype) if noise is None else noise
        known = inpainting.inpainting(prefix, mask, sample)
        if guidance not in GUIDANCE:
            raise ValueError(f"guidance must be one of {GUIDANCE}, got {guidance!r}")
        if known is not None and guidance == "autograd":
            return inpainting.rtc_guided_euler(velocity, sample, num_steps, known, condition)
        if known is not None:  # the levels after each step: times[1:], then t = 0
            path = inpainting.known_path(known, [inpainting.flow_level(t) for t in [*times[1:], 0.0]], dtype)
        for i, time in enumerate(times):
            t = torch.full((shape[0],), time, device=device, dtype=dtype)
            sample = euler.step(sample, velocity(sample, t, condition), num_steps)
            if known is not None:
                sample = inpainting.put_back(sample, known, path[i])
        return sample

    @torch.no_grad()
    def probe(
        self,
        velocity: Denoiser,
        noise: torch.Tensor,
        num_steps: int = 2,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The velocities at the first two evaluations of a ``num_steps`` Euler run from ``noise``; at
        two steps, ProbeFlow's probe (t = 1 on the noise, t = 0.5 on the Euler look-ahead). The same two
        calls, on the same inputs, as :meth:`sample` makes first."""
        check_steps(num_steps, minimum=2, why=PROBE_WHY)
        batch, times = noise.shape[0], euler.timesteps(num_steps)
        v_start = velocity(noise, torch.full((batch,), times[0], device=noise.device, dtype=noise.dtype), condition)
        ahead = euler.step(noise, v_start, num_steps)
        t_ahead = torch.full((batch,), times[1], device=noise.device, dtype=noise.dtype)
        return v_start, velocity(ahead, t_ahead, condition)
