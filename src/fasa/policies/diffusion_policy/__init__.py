"""The Diffusion Policy family: one composition (windows, normalization, encoders, checkpoints,
tracing, :class:`fasa.runtime.FASAPolicy`) with a denoiser network and an objective chosen by
name: Chi et al.'s U-Net with DDPM, an RDT-style diffusion transformer, a flow-matching policy.

The names load lazily, so that the torch-free :mod:`.configuration` can be imported (by the
command line's argument checks) without loading torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
    from fasa.policies.diffusion_policy.modeling import DiffusionPolicy

__all__ = ["DiffusionPolicy", "DiffusionPolicyConfig"]


def __getattr__(name: str):
    if name == "DiffusionPolicy":
        from fasa.policies.diffusion_policy.modeling import DiffusionPolicy

        return DiffusionPolicy
    if name == "DiffusionPolicyConfig":
        from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig

        return DiffusionPolicyConfig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
