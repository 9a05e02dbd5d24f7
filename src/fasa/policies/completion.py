"""State completion: the state dims only the camera shows, filled in for a state policy's denoiser.

A visuomotor observation holds the robot's proprio and a few task entries (tool pose, goal)
but not the objects' poses, which a state policy's denoiser was trained on. Two steps bridge
them:

* from the demonstrations, :func:`match_state_dims` finds which state dims the rgb state
  holds as they are, and :func:`find_derived_dims` which of the rest follow linearly from
  those and the others (PickCube's tool-to-cube vector follows from the cube's position);
* at run time, :class:`StateCompletion` copies the matched dims, estimates the camera-only
  ones with a linear head on the frame's feature and the rgb state, and computes the derived
  ones with their fixed map: a completed state in the state policy's normalized units.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fasa.policies.normalization import Normalizer, standardize

ESTIMATED = -1
"""A ``state_completion`` entry for a dim the head estimates from the camera."""
DERIVED = -2
"""A ``state_completion`` entry for a dim that is a fixed linear function of the others."""


def match_state_dims(rgb_states: list[np.ndarray], full_states: list[np.ndarray], atol: float = 1e-5) -> list[int]:
    """For each dim of the flat state observations, the rgb state dim that equals it in every
    frame (-1 where none does: what only the camera shows, such as the object's pose).

    Both lists hold the same episodes step for step (``load_privileged_states``). Matching by
    value keeps the layouts' key orders out of the code: the rgb state is sorted by key, the
    flat state is in the task's own order.
    """
    rgb, full = np.concatenate(rgb_states), np.concatenate(full_states)
    if len(rgb) != len(full):
        raise ValueError(f"the two state sets differ in length ({len(rgb)} vs {len(full)} frames)")
    matches = []
    for column in full.T:
        error = np.abs(rgb - column[:, None]).max(axis=0)
        best = int(error.argmin())
        matches.append(best if error[best] <= atol else ESTIMATED)
    return matches


def find_derived_dims(
    rgb_states: list[np.ndarray], full_states: list[np.ndarray], completion: list[int], atol: float = 1e-4
) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Which camera-only dims (-1 in ``completion``) are exact linear functions of the rgb
    state and the camera-only dims before them: PickCube's tool-to-cube and cube-to-goal
    vectors follow from the cube's position, the tool pose and the goal.

    Returns the completion with those dims marked -2, and the affine map in raw units that
    gives them, in completion order: ``derived = A @ [rgb state, estimated dims] + k`` (A has a
    column per rgb state dim, then one per remaining -1 dim, in order). A head that estimates
    only the rest cannot contradict itself, as separately learned dims can.

    The fit uses every other episode and must hold on all of them: on a few episodes an
    object that barely moves fits some linear map exactly by chance. Fewer than two
    episodes derive nothing.
    """
    rgb, full = np.concatenate(rgb_states).astype(np.float64), np.concatenate(full_states).astype(np.float64)
    fitted = np.concatenate([np.full(len(episode), index % 2 == 0) for index, episode in enumerate(rgb_states)])
    ones = np.ones((len(rgb), 1))
    completion = list(completion)
    base: list[int] = []
    maps: list[tuple[int, np.ndarray]] = []
    for dim, source in enumerate(completion):
        if source != ESTIMATED:
            continue
        inputs = np.concatenate([rgb, full[:, base], ones], axis=1)
        coefficients, *_ = np.linalg.lstsq(inputs[fitted], full[fitted, dim], rcond=None)
        if len(rgb_states) > 1 and np.abs(inputs @ coefficients - full[:, dim]).max() <= atol:
            completion[dim] = DERIVED
            maps.append((len(base), coefficients))
        else:
            base.append(dim)
    weight = np.zeros((len(maps), rgb.shape[1] + len(base)))
    bias = np.zeros(len(maps))
    for row, (known, coefficients) in enumerate(maps):
        weight[row, : rgb.shape[1] + known] = coefficients[:-1]
        bias[row] = coefficients[-1]
    return completion, weight, bias


class StateCompletion(nn.Module):
    """The completed state (B, T, len(completion)) from the rgb state and each frame's feature.

    ``completion`` has one entry per completed dim: the rgb state dim it copies, -1 where the
    head estimates it, -2 where it is derived. ``target`` normalizes the completed state as the
    state policy whose denoiser reads it was normalized; it starts as the identity and is set
    by the caller (:meth:`fasa.policies.diffusion_policy.DiffusionPolicy.completing`) or a
    checkpoint. The derived dims' map is stored in normalized units:
    ``derived = [normalized rgb state, estimated dims] @ derived_weight.T + derived_bias``.
    """

    def __init__(self, completion: tuple[int, ...], obs_dim: int, feature_dim: int) -> None:
        super().__init__()
        source = torch.tensor(completion)
        copied, estimated, derived = (
            torch.nonzero(mask)[:, 0] for mask in (source >= 0, source == ESTIMATED, source == DERIVED)
        )
        self.head = nn.Linear(feature_dim + obs_dim, len(estimated))
        self.target = Normalizer.identity(len(completion))
        self.register_buffer("derived_weight", torch.zeros(len(derived), obs_dim + len(estimated)))
        self.register_buffer("derived_bias", torch.zeros(len(derived)))
        # index buffers follow from the config: not saved
        self.register_buffer("copy_from", source[copied], persistent=False)
        self.register_buffer("copied_at", copied, persistent=False)
        self.register_buffer("estimated_at", estimated, persistent=False)
        self.register_buffer("derived_at", derived, persistent=False)
        # cat([copied, estimated, derived dims])[..., order] puts every dim back in its place
        self.register_buffer("order", torch.argsort(torch.cat([copied, estimated, derived])), persistent=False)

    def estimate(self, features: torch.Tensor, normalized: torch.Tensor) -> torch.Tensor:
        """The head's estimate of the camera-only dims, in the target's normalized units."""
        return self.head(torch.cat([features, normalized], dim=-1))

    def forward(
        self, state: torch.Tensor, features: torch.Tensor, normalized: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The normalized completed state, and the estimated dims it holds (the head's output).

        ``state``: the raw rgb state (B, T, obs_dim); ``normalized``: the same in the policy's units.
        """
        copied = self.target(state[..., self.copy_from], self.copied_at)
        estimated = self.estimate(features, normalized)
        derived = torch.cat([normalized, estimated], dim=-1) @ self.derived_weight.T + self.derived_bias
        return torch.cat([copied, estimated, derived], dim=-1)[..., self.order], estimated

    @torch.no_grad()
    def set_derived_map(self, weight: np.ndarray, bias: np.ndarray, inputs: Normalizer) -> None:
        """Store the derived dims' raw-unit map ``A @ [rgb state, estimated dims] + k`` in the
        normalized units the layers work in; ``inputs`` normalizes the rgb state."""
        mean, std = self.target.mean.double(), self.target.std.double()
        inputs_mean = torch.cat([inputs.mean.double(), mean[self.estimated_at]])
        inputs_std = torch.cat([inputs.std.double(), std[self.estimated_at]])
        weight, bias = torch.as_tensor(weight, dtype=torch.float64), torch.as_tensor(bias, dtype=torch.float64)
        expected = tuple(self.derived_weight.shape)
        if tuple(weight.shape) != expected or tuple(bias.shape) != expected[:1]:
            raise ValueError(f"derived_map must be A {expected} and k {expected[:1]}, got {tuple(weight.shape)}")
        derived_std = std[self.derived_at]
        self.derived_weight.copy_(weight * inputs_std / derived_std[:, None])
        self.derived_bias.copy_(standardize(weight @ inputs_mean + bias, mean[self.derived_at], derived_std))

    def targets(self, full_states: np.ndarray) -> np.ndarray:
        """The head's training targets from flat simulator states (N, len(completion)): the
        camera-only dims, normalized as the frozen denoiser reads them."""
        estimated = self.estimated_at.numpy()
        return self.target.normalize_array(full_states[:, estimated], estimated)
