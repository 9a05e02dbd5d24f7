"""The denoisers and objectives a Diffusion Policy can be built with, by the names its config gives.

Denoisers: ``unet1d`` (:mod:`.unet`) and ``dit`` (:mod:`.dit`); objectives: ``ddpm`` and
``flow`` (:mod:`.objective`). A new denoiser is a module with a builder ``config -> nn.Module``
whose forward is ``(sample (B, T, act_dim), timestep (B,), condition (B, global_cond_dim)) ->
(B, T, act_dim)``, plus an entry in :data:`DENOISERS`; the timestep is a long or a float tensor,
as the objective's ``timestep_dtype`` says. A new objective is a class implementing
:class:`~fasa.policies.diffusion_policy.objective.Objective`, plus an entry in :data:`OBJECTIVES`
(and its samplers in :data:`~fasa.policies.diffusion_policy.configuration.OBJECTIVE_KINDS`).
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.dit import build_dit
from fasa.policies.diffusion_policy.objective import DDPMObjective, FlowMatchingObjective, Objective
from fasa.policies.diffusion_policy.unet import build_unet

DENOISERS: dict[str, Callable[[DiffusionPolicyConfig], nn.Module]] = {"unet1d": build_unet, "dit": build_dit}
OBJECTIVES: dict[str, Callable[[DiffusionPolicyConfig], Objective]] = {
    "ddpm": DDPMObjective,
    "flow": FlowMatchingObjective,
}


def _lookup(table: dict, kind: str, name: str):
    if name not in table:
        raise ValueError(f"unknown {kind} {name!r}; choose one of {sorted(table)}")
    return table[name]


def build_denoiser(config: DiffusionPolicyConfig) -> nn.Module:
    return _lookup(DENOISERS, "denoiser", config.denoiser)(config)


def build_objective(config: DiffusionPolicyConfig) -> Objective:
    return _lookup(OBJECTIVES, "objective", config.objective)(config)
