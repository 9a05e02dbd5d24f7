"""A camera policy built on a state policy's denoiser: the encoder and its head learn the state dims only the
camera shows (the cube's pose), the denoiser, its conditioning's normalization and the action scaling stay the
state policy's, frozen. `fasa train --from-state-policy` builds it; see :mod:`fasa.policies.completion` for how
the dims are matched and derived.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from torch import nn

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig

Policy = TypeVar("Policy", bound=nn.Module)
"""The policy class built (:class:`~fasa.policies.diffusion_policy.modeling.DiffusionPolicy`, which calls this
function from its ``completing`` and so is not imported here)."""


def completing_policy(
    cls: type[Policy],
    state_policy: Policy,
    state_completion: list[int],
    image_size: int,
    vision_feature_dim: int,
    obs_mean: np.ndarray,
    obs_std: np.ndarray,
    encoder_keypoints: int = 0,
    derived_map: tuple[np.ndarray, np.ndarray] | None = None,
) -> Policy:
    """A visuomotor policy on ``state_policy``'s denoiser: its encoder and head (untrained)
    fill the state dims that ``state_completion`` marks -1 from the camera.

    The denoiser's weights and the completed state's normalization are the state policy's and
    stay frozen; ``obs_mean``/``obs_std`` normalize the rgb state (``len(obs_mean)`` dims).
    ``derived_map``: the -2 dims' affine map in raw units, ``(A, k)`` as
    :func:`fasa.policies.completion.find_derived_dims` returns it.
    """
    source = state_policy.config
    if source.uses_images:
        raise ValueError("completing() builds on a state policy, got a visuomotor one")
    if len(state_completion) != source.obs_dim:
        raise ValueError(
            f"state_completion has {len(state_completion)} entries, the state policy's obs_dim is {source.obs_dim}"
        )
    settings = {k: v for k, v in source.to_dict().items() if k not in ("obs_dim", "extra")}
    config = DiffusionPolicyConfig(
        **settings
        | {
            "obs_dim": len(obs_mean),
            "image_size": image_size,
            "vision_feature_dim": vision_feature_dim,
            "encoder_keypoints": encoder_keypoints,
            "state_completion": tuple(state_completion),
        }
    )
    policy = cls(config, obs_mean=obs_mean, obs_std=obs_std)
    policy.denoiser.load_state_dict(state_policy.denoiser.state_dict())
    policy.denoiser.requires_grad_(False)
    policy.completion.target.load_state_dict(state_policy.normalizer.state_dict())
    if state_policy.action_normalizer is not None:
        policy.action_normalizer.load_state_dict(state_policy.action_normalizer.state_dict())
    if config.derived_dims:
        if derived_map is None:
            raise ValueError(f"state_completion derives {config.derived_dims} dims: pass their derived_map")
        policy.completion.set_derived_map(*derived_map, inputs=policy.normalizer)
    return policy


__all__ = ["completing_policy"]
