"""The denoiser-consistency probe: a step count from how much the denoiser's answer moves.

ProbeFlow (arXiv 2603.17850) runs a flow policy's velocity field twice before sampling, at
t = 1 on the noise and at t = 0.5 on the Euler look-ahead, and reads the cosine between the two
velocities: a straight path (cosine near 1) needs few steps. Its rule,

    steps = clip(2 + 2 floor((1 - cos) / tau), lo, hi),

is kept here with ProbeFlow's [2, 20] replaced by a range [lo, hi] (a fixed one, or the one FASA's
range adaptor sets). The probe's two evaluations are the first two of the sampler's own ``lo``-step
run from the request's noise: for flow at lo = 2, exactly ProbeFlow's; for DDIM / DPM-Solver++, the
agreement of the two clean chunks (x0) they predict. (Why not DDIM's noisiest timestep: there x0 is
the noise divided by a tiny sqrt(alpha_bar), and its agreement says little about the request.)

The probe's calls are real denoiser calls and are counted. A call the sampling that follows makes
again, bit for bit, is answered from the probe's record: routed to ``lo``, the run reuses both (as
ProbeFlow reuses its probe when it routes to 2), and a flow run always starts with the t = 1 call.
``calls`` is what the denoiser actually ran.

The probe is an add-on, not part of FASA's rule: a configuration turns it on with ``probe_tau``, a policy offers it
with ``generate_probed`` (:class:`ProbedPolicy`), and :meth:`fasa.runtime.FASARuntime.act` runs it through
:func:`probed_sampling`. :func:`check_probe_host` is the one place that says where it runs and refuses it elsewhere
(`fasa serve`, the LeRobot wrapper) with one text.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fasa.config import FASAConfig
from fasa.controller import Decision
from fasa.errors import UsageError
from fasa.policy_protocol import Encoding, FASAPolicy

PROBE_BASE = 2
"""ProbeFlow's fewest steps, and the probe's own evaluations: a range starts at 2 or above."""


def probe_steps(cosine: float, tau: float, lo: int, hi: int) -> int:
    """steps = clip(2 + 2 floor((1 - cos) / tau), lo, hi); a non-finite cosine gives ``hi``."""
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau=}")
    if lo > hi:
        raise ValueError(f"the probe's range is empty, got {lo=} > {hi=}")
    if not math.isfinite(cosine):
        return hi
    wanted = PROBE_BASE + 2 * math.floor(max(0.0, 1.0 - cosine) / tau)
    return min(max(wanted, lo), hi)


def probe_range(config: FASAConfig, decision: Decision) -> tuple[int, int]:
    """Where the probe may choose: [min_steps, max_steps] for a fixed range (mode ``baseline``), else
    the whole step counts inside the range FASA's range adaptor decided for this request."""
    if config.mode == "baseline":
        lo, hi = config.min_steps, decision.steps
    else:
        lo = int(config.clip(math.ceil(decision.s_min)))
        hi = int(config.clip(math.floor(decision.s_max)))
    if config.max_steps < PROBE_BASE:
        raise ValueError(f"the probe needs max_steps >= {PROBE_BASE} (its own evaluations), got {config.max_steps=}")
    lo = max(lo, PROBE_BASE)
    return lo, max(lo, hi)


@dataclass(frozen=True)
class ProbeOutcome:
    """What the probe measured and what it cost."""

    cosine: float
    """Cosine between the two probe evaluations (x0 chunks for diffusion, velocities for flow)."""
    steps: int
    """The step count of the sampling it chose."""
    calls: int
    """Denoiser calls spent on the request: the probe's two plus the sampling's, less those reused."""
    lo: int
    hi: int
    """The range it chose in."""


@runtime_checkable
class ProbedPolicy(FASAPolicy, Protocol):
    """A policy that can also let the denoiser-consistency probe pick the step count (``FASAConfig.probe_tau``)."""

    def generate_probed(
        self, encoding: Encoding, tau: float, lo: int, hi: int, generator: Any = None
    ) -> tuple[np.ndarray, ProbeOutcome]:
        """Sample an action chunk at the step count the probe picks in [lo, hi]."""


class ProbeUnsupported(UsageError, TypeError):
    """A configuration sets ``probe_tau`` where the probe cannot run (a TypeError too: the policy or host lacks
    the capability)."""


def check_probe_host(config: FASAConfig, subject: str, host: str | None = None, policy: Any = None) -> None:
    """Refuse ``config``'s probe where it cannot run; the one place that says where it runs.

    The probe runs in :meth:`fasa.runtime.FASARuntime.act` (``host`` None), for a ``policy`` with
    ``generate_probed``. Any other ``host`` refuses it: `fasa serve` (its batcher fixes a request's step count
    before the sampling starts, where the probe decides it from the sampling's first two calls) and the LeRobot
    wrapper (LeRobot's own loop samples). ``subject`` names what asked for it (a mode, ``FASAConfig.probe_tau``).
    """
    if config.probe_tau is None:
        return
    if host is None:
        if isinstance(policy, ProbedPolicy):
            return
        host = f"{type(policy).__name__} (no generate_probed)"
    raise ProbeUnsupported(
        f"{subject}: {host} does not run the denoiser-consistency probe (probe_tau); it runs through "
        "FASARuntime.act, for a policy with generate_probed; choose a mode without the probe"
    )


def probed_sampling(
    policy: Any, config: FASAConfig, encoding: Encoding, decision: Decision, generator: Any = None
) -> tuple[Any, ProbeOutcome] | None:
    """A request's first sampling with the probe: the chunk at the step count the probe picks inside the decided
    range (:func:`probe_range`), and what it measured. None where ``config`` runs no probe or the controller fell
    back to ``max_steps`` (the request samples at ``decision.steps`` then)."""
    if config.probe_tau is None or decision.fallback:
        return None
    lo, hi = probe_range(config, decision)
    return policy.generate_probed(encoding, config.probe_tau, lo, hi, generator)


class _ReplayingDenoiser:
    """Counts denoiser calls, answering a call identical to a recorded one from the record."""

    def __init__(self, denoiser: Any) -> None:
        self.denoiser = denoiser
        self.calls = 0
        self.recorded: list[tuple[Any, Any, Any, Any]] = []
        self.recording = True

    def __call__(self, sample, timestep, condition):
        import torch

        if not self.recording:
            for old_sample, old_timestep, old_condition, output in self.recorded:
                if (
                    old_condition is condition
                    and torch.equal(torch.as_tensor(old_timestep), torch.as_tensor(timestep))
                    and torch.equal(old_sample, sample)
                ):
                    return output
        self.calls += 1
        output = self.denoiser(sample, timestep, condition)
        if self.recording:
            self.recorded.append((sample.clone(), torch.as_tensor(timestep).clone(), condition, output))
        return output


def cosine_of(first, second) -> float:
    """Cosine between two chunks, flattened (torch tensors), in float64."""
    import torch

    a, b = first.flatten().double(), second.flatten().double()
    norm = float(torch.linalg.vector_norm(a) * torch.linalg.vector_norm(b))
    if norm == 0.0 or not math.isfinite(norm):
        return math.nan
    return float(torch.dot(a, b)) / norm


def sample_probed(
    sampler: Any,
    denoiser: Any,
    shape: tuple[int, ...],
    tau: float,
    lo: int,
    hi: int,
    *,
    condition: Any = None,
    generator: Any = None,
):
    """Probe the ``lo``-step run from the request's noise, pick the step count, and sample from that noise.

    Returns (sample, ProbeOutcome). ``sampler`` is a :mod:`fasa.sampling` sampler (it has ``probe``).
    """
    from fasa.sampling import initial_noise

    noise = initial_noise(shape, generator)
    counted = _ReplayingDenoiser(denoiser)
    first, second = sampler.probe(counted, noise, lo, condition=condition, generator=generator)
    cosine = cosine_of(first, second)
    steps = probe_steps(cosine, tau, lo, hi)
    counted.recording = False
    sample = sampler.sample(counted, shape, steps, condition=condition, generator=generator, noise=noise)
    return sample, ProbeOutcome(cosine=cosine, steps=steps, calls=counted.calls, lo=lo, hi=hi)


__all__ = [
    "PROBE_BASE",
    "ProbeOutcome",
    "ProbeUnsupported",
    "ProbedPolicy",
    "check_probe_host",
    "cosine_of",
    "probe_range",
    "probe_steps",
    "probed_sampling",
    "sample_probed",
]
