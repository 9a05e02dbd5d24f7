"""Forward-only inpainting: a sample whose known part (a prefix of actions, with per-index weights) is kept.

Real-time chunking (Black, Galliker, Levine 2025, arXiv 2506.07339) asks a new chunk to agree with the actions the
robot executes while it is computed (frozen, weight 1) and to lean toward the previous chunk over the rest of their
overlap (RTC's decaying soft mask, :func:`fasa.request.rtc_weights`). RTC does it with guidance through the
denoiser's Jacobian (autograd); here it is done RePaint-style (Lugmayr et al. 2022): after every step the known
part is put back, noised to the level the sample is at, so that no gradient is needed and the denoiser call stays
whatever engine computes it (a traced module, ONNX Runtime, OpenVINO).

Every sampler here moves a sample along a path ``x = a * y + s * eps`` from pure noise to the clean chunk ``y``:

- diffusion (DDPM, DDIM, DPM-Solver++), a variance-preserving process: ``a = sqrt(alpha_bar)``,
  ``s = sqrt(1 - alpha_bar)`` at the sample's timestep (DPM-Solver++'s ``sigma`` parameter gives the same pair:
  ``a = 1 / sqrt(1 + sigma^2)``, ``s = sigma * a``);
- Euler flow matching (:mod:`fasa.sampling.euler`'s convention ``x_t = t * noise + (1 - t) * actions``):
  ``a = 1 - t``, ``s = t``.

At each level the sampler reaches (the start, and after every step; a flow sample starts at the noise itself,
where the known part lies already), with ``y`` the target, ``m`` the weights (broadcast over the action dims) and
``eps`` the run's own starting noise:

    x <- (1 - m) * x + m * (a * y + s * eps)

At the end of every run ``a = 1`` and ``s = 0`` (the clean level), so an index of weight 1 comes out as ``y``
itself: the hard prefix. An index of weight w in (0, 1) is pulled toward ``y`` at every level, less as w falls;
weight 0 leaves the sampler's own arithmetic, bit for bit. The known part is noised with the run's starting noise
rather than a fresh draw (RePaint's): a fresh draw would consume the request's generator (DDPM draws its variance
noise from it), and the DDIM and Euler paths are deterministic functions of their starting noise, on which the
known part then lies. The levels are computed once per request (:func:`known_path`), so a step costs one
``torch.lerp`` more than without a prefix.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class Inpainting(NamedTuple):
    """The known part of one sampling run, in the sampler's sample space."""

    target: torch.Tensor
    """``y``: (B or 1, H, A), the sample's own shape (the values at indices of weight 0 are not read)."""
    weights: torch.Tensor
    """``m``: broadcastable to the sample, (B or 1, H, 1) as :func:`inpainting` makes it."""
    noise: torch.Tensor
    """``eps``: the run's starting noise (B, H, A)."""


def inpainting(prefix: torch.Tensor | None, mask: torch.Tensor | None, noise: torch.Tensor) -> Inpainting | None:
    """``prefix`` and ``mask`` checked against the run's ``noise`` (None, None: no inpainting).

    ``prefix``: (H, A) or (B or 1, H, A), the target in the sample's units; ``mask``: per index (H,), per sample
    and index (B or 1, H), or already broadcastable (B or 1, H, A), in [0, 1]. A ValueError names what does not fit.
    """
    if prefix is None and mask is None:
        return None
    if prefix is None or mask is None:
        raise ValueError("inpainting needs both prefix and mask (or neither)")
    shape = tuple(noise.shape)
    prefix = torch.as_tensor(prefix, dtype=noise.dtype, device=noise.device)
    mask = torch.as_tensor(mask, dtype=noise.dtype, device=noise.device)
    if prefix.ndim == 2:
        prefix = prefix[None]
    if prefix.shape[1:] != shape[1:] or prefix.shape[0] not in (1, shape[0]):
        raise ValueError(
            f"prefix must be of the sample's shape {shape} (or one sample of it), got {tuple(prefix.shape)}"
        )
    if mask.ndim == 1:
        mask = mask[None]
    if mask.ndim == 2:
        mask = mask[..., None]
    if mask.ndim != 3 or mask.shape[1] != shape[1] or mask.shape[0] not in (1, shape[0]):
        raise ValueError(f"mask must have one weight per index of the sample's {shape[1]}, got {tuple(mask.shape)}")
    if bool((mask < 0).any()) or bool((mask > 1).any()):
        raise ValueError("mask weights must lie in [0, 1]")
    return Inpainting(prefix, mask, noise)


def blend(sample: torch.Tensor, known: Inpainting, a: torch.Tensor | float, s: torch.Tensor | float) -> torch.Tensor:
    """``(1 - m) * x + m * (a * y + s * eps)``: the known part put back at the level ``(a, s)`` (see the module)."""
    return put_back(sample, known, a * known.target + s * known.noise)


def known_path(known: Inpainting, levels: list[tuple], dtype: torch.dtype) -> torch.Tensor:
    """``a_l * y + s_l * eps`` at every level ``(a_l, s_l)`` of a run, stacked (levels, B or 1, H, A): computed once
    per request, so that a step puts the known part back with one operation (:func:`put_back`)."""
    a, s = (torch.stack([torch.as_tensor(level[i], dtype=torch.float64) for level in levels]) for i in (0, 1))
    shape = (len(levels),) + (1,) * known.target.ndim
    a, s = a.to(dtype).reshape(shape).to(known.target.device), s.to(dtype).reshape(shape).to(known.target.device)
    return a * known.target + s * known.noise


def put_back(sample: torch.Tensor, known: Inpainting, noised: torch.Tensor) -> torch.Tensor:
    """``(1 - m) * x + m * noised`` as ``torch.lerp``, which computes ``noised - (noised - x) * (1 - m)`` for
    m >= 0.5: exactly ``noised`` where m is 1 (a finite x), so a hard index ends as the target itself."""
    return torch.lerp(sample, noised.expand_as(sample), known.weights.expand_as(sample))


def diffusion_level(alpha_bar: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sqrt(alpha_bar), sqrt(1 - alpha_bar))``: where a variance-preserving sample at ``alpha_bar`` lies."""
    alpha_bar = torch.as_tensor(alpha_bar, dtype=torch.float64)
    return alpha_bar.sqrt(), (1 - alpha_bar).clamp(min=0).sqrt()


def sigma_level(sigma: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """DPM-Solver++'s ``sigma`` (``sqrt((1 - alpha_bar) / alpha_bar)``) as ``(a, s)``: ``1 / sqrt(1 + sigma^2)``
    and ``sigma`` times that (diffusers' ``_sigma_to_alpha_sigma_t``)."""
    sigma = torch.as_tensor(sigma, dtype=torch.float64)
    a = 1 / (sigma**2 + 1).sqrt()
    return a, sigma * a


def flow_level(t: float) -> tuple[float, float]:
    """``(1 - t, t)``: where a flow-matching sample at time ``t`` lies (``x_t = t * noise + (1 - t) * actions``)."""
    return 1.0 - t, t


GUIDANCE_CLIP = 5.0
"""RTC's beta: the most the guidance weight may reach (at the noisy end the pseudo-inverse weight grows without
bound)."""


def rtc_guided_euler(
    velocity,
    noise: torch.Tensor,
    num_steps: int,
    known: Inpainting,
    condition=None,
    clip: float = GUIDANCE_CLIP,
) -> torch.Tensor:
    """RTC's own guidance (Black, Galliker, Levine 2025, Algorithm 1: pseudo-inverse guidance, PiGDM, through the
    denoiser's Jacobian by autograd): the reference the forward-only :func:`blend` is compared against.

    In RTC's time tau = 1 - t (0: noise, 1: actions) and this project's ``x_t = t * noise + (1 - t) * actions``,
    ``v = noise - actions``, each of the ``num_steps`` Euler steps is

        A1 = x - t * v(x, t)                                 (the clean chunk the velocity implies)
        g = J^T [ m * (y - A1) ],   J = dA1 / dx             (one vector-Jacobian product)
        r2 = t^2 / ((1 - t)^2 + t^2),  c = min(clip, t / ((1 - t) * r2))   (RTC's (1 - tau) / (tau r_tau^2))
        x <- x + dt * v + (1 / N) * c * g

    The target's weights ``m`` are the same soft mask; nothing freezes the prefix exactly, so the hard indices come
    out near ``y``, not equal to it. It needs a denoiser autograd can differentiate (torch's eager module), and the
    graph of one call per step.
    """
    from fasa.sampling import euler

    times = euler.timesteps(num_steps)
    with torch.inference_mode(False), torch.enable_grad():
        # inference tensors (an encoding's condition) cannot be saved for backward: copies outside that mode
        condition = condition.clone() if isinstance(condition, torch.Tensor) else condition
        target, weights = known.target.clone(), known.weights.clone()
        sample = noise.clone()
        for time in times:
            sample = sample.detach().requires_grad_(True)
            t = torch.full((sample.shape[0],), time, device=sample.device, dtype=sample.dtype)
            v = velocity(sample, t, condition)
            clean = sample - time * v
            (g,) = torch.autograd.grad(clean, sample, grad_outputs=(target - clean).detach() * weights)
            r2 = time**2 / ((1 - time) ** 2 + time**2)
            c = clip if time >= 1.0 else min(clip, time / ((1 - time) * r2))
            sample = euler.step(sample.detach(), v.detach(), num_steps) + (c / num_steps) * g
    return sample.detach()


__all__ = [
    "GUIDANCE_CLIP",
    "Inpainting",
    "blend",
    "diffusion_level",
    "flow_level",
    "inpainting",
    "known_path",
    "put_back",
    "rtc_guided_euler",
    "sigma_level",
]
