"""The image encoder of the visuomotor Diffusion Policy.

A plain conv net, as ManiSkill3's own RGB Diffusion Policy baseline uses: 3x3 conv + ReLU +
2x2 max-pool stages, then one linear layer to the feature. Small enough to train on a CPU
at 64x64; its output conditions the denoiser and is FASA's visual feature.
"""

from __future__ import annotations

import torch
from torch import nn


class SpatialSoftmax(nn.Module):
    """Keypoints: a 1x1 conv to ``keypoints`` maps, each softmaxed over the image, and the
    expected (x, y) of each, in [-1, 1] (robomimic's and Diffusion Policy's image pooling).

    Where a flattened map must learn every object position from the demonstrations' few
    placements, an expected coordinate moves with the object by construction.
    """

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.to_maps = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.to_maps(x)
        batch, keypoints, height, width = maps.shape
        weights = maps.flatten(2).softmax(-1).reshape(batch, keypoints, height, width)
        ys = torch.linspace(-1, 1, height, device=x.device)
        xs = torch.linspace(-1, 1, width, device=x.device)
        expected_x = (weights.sum(2) * xs).sum(-1)
        expected_y = (weights.sum(3) * ys).sum(-1)
        return torch.cat([expected_x, expected_y], dim=-1)


class PlainConvEncoder(nn.Module):
    """``keypoints`` = 0: ManiSkill3's baseline (flatten the last map into a linear layer);
    > 0: the last stage keeps its resolution and a spatial softmax of that many keypoints
    feeds the linear layer instead (same convs, same cost)."""

    def __init__(
        self,
        image_size: int,
        feature_dim: int = 256,
        channels: tuple[int, ...] = (16, 32, 64, 128),
        keypoints: int = 0,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for stage, out in enumerate(channels):
            layers += [nn.Conv2d(width, out, 3, padding=1), nn.ReLU(inplace=True)]
            if not (keypoints and stage == len(channels) - 1):
                layers.append(nn.MaxPool2d(2))
            width = out
        self.convs = nn.Sequential(*layers)
        if keypoints:
            self.project = nn.Sequential(
                SpatialSoftmax(width, keypoints), nn.Linear(2 * keypoints, feature_dim), nn.ReLU()
            )
        else:
            side = image_size // 2 ** len(channels)
            self.project = nn.Sequential(nn.Flatten(), nn.Linear(width * side * side, feature_dim), nn.ReLU())
        self.image_size = image_size

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """``frames``: uint8 (N, H, W, 3) as the camera gives them; returns (N, feature_dim)."""
        if frames.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(
                f"frames must be (N, {self.image_size}, {self.image_size}, 3) uint8, got {tuple(frames.shape)}"
            )
        x = frames.permute(0, 3, 1, 2).float().div(255.0).sub(0.5)
        return self.project(self.convs(x))


def random_shift(frames: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Shift each sample's frames by up to ``pad`` pixels (edge-padded, then cropped back).

    ``frames``: uint8 (B, T, H, W, 3); the T observed frames of one sample move together, so
    the motion between them is kept. The augmentation of DrQ and of Diffusion Policy's
    image runs (there a random crop): with 100 demonstrations an encoder otherwise learns to
    recognize the episode instead of the scene.
    """
    if pad <= 0:
        return frames
    batch, horizon, height, width, _ = frames.shape
    x = frames.permute(0, 1, 4, 2, 3).reshape(batch, horizon * 3, height, width).float()
    x = torch.nn.functional.pad(x, (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (batch, 2), generator=generator)
    out = torch.stack([x[b, :, dy : dy + height, dx : dx + width] for b, (dy, dx) in enumerate(offsets.tolist())])
    return out.reshape(batch, horizon, 3, height, width).permute(0, 1, 3, 4, 2).to(torch.uint8)
