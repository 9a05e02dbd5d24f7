"""The reference Diffusion Policy (Chi et al.), as ManiSkill3's own baseline builds it."""

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.modeling import DiffusionPolicy

__all__ = ["DiffusionPolicy", "DiffusionPolicyConfig"]
