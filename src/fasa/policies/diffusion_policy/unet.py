"""ConditionalUnet1D (Chi et al., Diffusion Policy): a 1-D temporal U-Net with FiLM conditioning.

Each residual block sees the condition (diffusion-step embedding + observation features)
through a per-channel scale and bias (FiLM). Written for this project after the paper's
description; the layout (kernel 5, 8 groups, Mish, sinusoidal step embedding, two residual
blocks per level) follows Diffusion Policy and ManiSkill3's baseline.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.tracing import denoiser_example, freeze_module


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, timestep: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        frequencies = torch.exp(-math.log(10000) * torch.arange(half, device=timestep.device) / (half - 1))
        angles = timestep.float()[:, None] * frequencies[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        # FiLM: the condition gives a scale and a bias per output channel.
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Predicts noise (or the clean sample) for an action sequence of shape (B, T, action_dim)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 64,
        down_dims: tuple[int, ...] = (64, 128, 256),
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        embed = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(embed), nn.Linear(embed, 4 * embed), nn.Mish(), nn.Linear(4 * embed, embed)
        )
        cond_dim = embed + global_cond_dim
        dims = [input_dim, *down_dims]
        levels = list(zip(dims[:-1], dims[1:], strict=True))

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for index, (dim_in, dim_out) in enumerate(levels):
            last = index == len(levels) - 1
            resample = nn.Identity() if last else nn.Conv1d(dim_out, dim_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([block(dim_in, dim_out), block(dim_out, dim_out), resample]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # Every up level upsamples: the finest down level's skip is unused, as in Chi et al.
        for dim_in, dim_out in reversed(levels[1:]):
            upsample = nn.ConvTranspose1d(dim_in, dim_in, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([block(2 * dim_out, dim_in), block(dim_in, dim_in), upsample]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], input_dim, 1)
        )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        x = sample.transpose(1, 2)  # (B, action_dim, T): convolve over time
        timestep = torch.as_tensor(timestep, device=x.device)
        if timestep.ndim == 0:
            timestep = timestep.expand(x.shape[0])
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for module in self.mid:
            x = module(x, cond)
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, cond), cond))
        return self.final(x).transpose(1, 2)


def freeze_unet(unet: ConditionalUnet1D, horizon: int, action_dim: int, cond_dim: int) -> torch.jit.ScriptModule | None:
    """A traced, frozen copy of ``unet`` for inference, or None where TorchScript fails.

    The trace takes a (B,) timestep tensor (see :mod:`fasa.policies.diffusion_policy.tracing`).
    """
    return freeze_module(unet, denoiser_example((horizon, action_dim), cond_dim, torch.long))


def build_unet(config: DiffusionPolicyConfig) -> ConditionalUnet1D:
    """The U-Net of a policy's config: actions in and out, conditioned on its observed frames."""
    return ConditionalUnet1D(
        input_dim=config.act_dim,
        global_cond_dim=config.global_cond_dim,
        diffusion_step_embed_dim=config.diffusion_step_embed_dim,
        down_dims=config.down_dims,
        kernel_size=config.kernel_size,
        n_groups=config.n_groups,
    )
