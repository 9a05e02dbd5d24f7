"""Which sampler and K a command runs a policy at: one rule for `fasa eval`, `fasa serve`, `fasa calibrate`,
`fasa bench`, `fasa ship` and `fasa tune` (through eval), so that the same ``--policy`` with the same options
samples the same way whichever command runs it.

The rule (:func:`resolve`):

1. the sampler: ``--sampler`` where given; else the one a ``--schedule`` was tuned on; else the policy's own, as
   the policy records it (a fasa checkpoint's ``config.json`` ``sampler``, ddpm where it names none, as
   :class:`~fasa.policies.diffusion_policy.configuration.DiffusionPolicyConfig` reads it; LeRobot's
   ``noise_scheduler_type``; a python policy's ``sampler_name``); else :data:`DEFAULT_SAMPLER` (a folder whose
   config cannot be read: the command names what is wrong with it when it loads it);
2. K: ``--base-steps`` where given; else the schedule's K where the sampler is the schedule's; else the policy's
   own K where the sampler is its own; else :func:`default_steps` (100 for ddpm, 16 for the others).

K goes with its sampler: on another sampler than its own a policy starts from that sampler's default K, not its
own K (a DDPM count is no DDIM count). Then the format checks the pair
(:attr:`fasa.policies.formats.PolicyFormat.check_sampling`): a sampler the policy's objective lacks, or a python
policy without ``use_sampler`` asked for another sampler or K, is a one-line UsageError. Nothing here imports
torch (a python policy's factory is called to read its own).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError

DEFAULT_SAMPLER = "ddpm"
"""The sampler where the policy records none that can be read (DiffusionPolicyConfig's default)."""
DDPM_STEPS = 100
"""K of DDPM where the policy's own K is not DDPM's: the U-Net's trained noise steps."""
FAST_STEPS = 16
"""K of the fast samplers (ddim, dpm, euler, ...) where the policy's own K is not theirs."""


def default_steps(sampler: str) -> int:
    """K when neither the options, a schedule nor the policy give one for ``sampler``: DDPM needs its trained
    steps, the fast samplers were built to take few."""
    return DDPM_STEPS if sampler == "ddpm" else FAST_STEPS


@dataclass(frozen=True)
class ResolvedPolicy:
    """A policy named on a command line, with the sampler and K it runs at under the one rule."""

    policy: str
    """The checkpoint folder, or MODULE:FACTORY of --policy-format python."""
    format: str
    """Its --policy-format (fasa.policies.formats.FORMATS)."""
    sampler: str
    base_steps: int
    own: tuple[str, int] | None
    """The sampler and K the policy records as its own (None: unreadable here; the command names why)."""

    @property
    def folder(self) -> Path:
        """The policy as a path (what run.json and the checks take)."""
        return Path(self.policy)


def resolve(
    policy: str | Path,
    format: str = "fasa",
    sampler: str | None = None,
    base_steps: int | None = None,
    *,
    tuned: tuple[str, int] | None = None,
    command: str = "this command",
    allowed: tuple[str, ...] | None = None,
) -> ResolvedPolicy:
    """The sampler and K ``policy`` runs at: ``sampler`` and ``base_steps`` where given (None: left out), else
    the schedule's (``tuned``: the sampler and K a schedule was tuned on), else the policy's own, else the
    defaults (the module's rule). ``command`` and ``allowed`` name the formats that command takes (for the
    message). Every mistake is a one-line UsageError naming the option."""
    from fasa.policies.formats import policy_format

    entry = policy_format(format, command, allowed)
    source = str(policy)
    own = entry.own_sampling(source)
    if sampler is None:
        sampler = tuned[0] if tuned is not None else own[0] if own is not None else DEFAULT_SAMPLER
    if base_steps is None:
        if tuned is not None and tuned[0] == sampler:
            base_steps = tuned[1]
        elif own is not None and own[0] == sampler:
            base_steps = own[1]
        else:
            base_steps = default_steps(sampler)
    if base_steps < 1:
        raise UsageError(f"--base-steps must be >= 1, got {base_steps}")
    entry.check_sampling(source, sampler, base_steps, own)
    return ResolvedPolicy(source, entry.name, sampler, int(base_steps), own)


__all__ = ["DDPM_STEPS", "DEFAULT_SAMPLER", "FAST_STEPS", "ResolvedPolicy", "default_steps", "resolve"]
