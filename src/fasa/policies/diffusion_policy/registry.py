"""The denoisers and objectives a Diffusion Policy can be built with, by the names its config gives.

A new denoiser (a transformer, say) is a module with a builder ``config -> nn.Module`` whose
forward is ``(sample (B, T, act_dim), timestep (B,), condition (B, global_cond_dim)) -> (B, T,
act_dim)``, plus an entry in :data:`DENOISERS`; a new objective is a class implementing
:class:`~fasa.policies.diffusion_policy.objective.Objective`, plus an entry in :data:`OBJECTIVES`.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.objective import DDPMObjective, Objective
from fasa.policies.diffusion_policy.unet import build_unet

DENOISERS: dict[str, Callable[[DiffusionPolicyConfig], nn.Module]] = {"unet1d": build_unet}
OBJECTIVES: dict[str, Callable[[DiffusionPolicyConfig], Objective]] = {"ddpm": DDPMObjective}


def _lookup(table: dict, kind: str, name: str):
    if name not in table:
        raise ValueError(f"unknown {kind} {name!r}; choose one of {sorted(table)}")
    return table[name]


def build_denoiser(config: DiffusionPolicyConfig) -> nn.Module:
    return _lookup(DENOISERS, "denoiser", config.denoiser)(config)


def build_objective(config: DiffusionPolicyConfig) -> Objective:
    return _lookup(OBJECTIVES, "objective", config.objective)(config)
