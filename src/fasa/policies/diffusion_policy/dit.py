"""An RDT-style diffusion transformer over the action chunk: the Diffusion Policy's second denoiser.

One token per predicted action (a linear map of the action, plus a fixed sinusoidal position),
as RDT (Liu et al., 2024) and Evo-1's action head arrange it. The observation enters twice,
the two ways RDT and DiT condition a transformer:

* as condition tokens, one per observed frame (that frame's part of the condition vector the
  U-Net receives: the normalized state, or the image feature beside it), which every block's
  cross-attention reads;
* with the diffusion timestep, as the vector whose adaLN-Zero modulation (DiT, Peebles & Xie)
  shifts, scales and gates each sub-layer: the step embedding plus a linear projection of the
  whole condition vector.

RMSNorm throughout and RMS-normalized queries and keys in every attention (QK-norm), as RDT
uses them to keep a small-batch training stable. The gates and the output layer start at zero,
so an untrained network is the zero map and each block starts as the identity.

Timesteps: the diffusers timestep of a DDPM objective (an integer below num_train_timesteps) or
the flow objective's t in [0, 1] scaled by
:data:`~fasa.policies.diffusion_policy.objective.FLOW_TIME_SCALE`: the network embeds either
as a float, with the U-Net's sinusoidal embedding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.unet import SinusoidalStepEmbedding

NORM_EPS = 1e-6


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: ``x`` (B, N, D) shifted and scaled per sample by (B, 1, D) vectors."""
    return x * (1 + scale) + shift


class Attention(nn.Module):
    """Multi-head attention of ``x`` over ``context`` (``context is x``: self-attention), with
    QK-norm: queries and keys RMS-normalized per head before the dot product."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(width, width)
        self.key_value = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.query_norm = nn.RMSNorm(width // heads, eps=NORM_EPS)
        self.key_norm = nn.RMSNorm(width // heads, eps=NORM_EPS)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        batch, length, width = x.shape
        head_dim = width // self.heads
        query = self.query(x).view(batch, length, self.heads, head_dim).transpose(1, 2)
        key, value = self.key_value(context).view(batch, -1, 2, self.heads, head_dim).permute(2, 0, 3, 1, 4)
        attended = F.scaled_dot_product_attention(self.query_norm(query), self.key_norm(key), value)
        return self.out(attended.transpose(1, 2).reshape(batch, length, width))


class DiTBlock(nn.Module):
    """Self-attention over the action tokens, cross-attention to the condition tokens, an MLP:
    each pre-normed (RMSNorm), adaLN-modulated by the conditioning vector and gated (adaLN-Zero)."""

    SUBLAYERS = 3

    def __init__(self, width: int, heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norms = nn.ModuleList(
            nn.RMSNorm(width, eps=NORM_EPS, elementwise_affine=False) for _ in range(self.SUBLAYERS)
        )
        self.self_attention = Attention(width, heads)
        self.cross_attention = Attention(width, heads)
        self.mlp = nn.Sequential(
            nn.Linear(width, mlp_ratio * width), nn.GELU(approximate="tanh"), nn.Linear(mlp_ratio * width, width)
        )
        # shift, scale and gate of each sub-layer
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 3 * self.SUBLAYERS * width))

    def forward(self, x: torch.Tensor, conditioning: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        (s1, c1, g1, s2, c2, g2, s3, c3, g3) = self.modulation(conditioning)[:, None].chunk(3 * self.SUBLAYERS, dim=-1)
        h = modulate(self.norms[0](x), s1, c1)
        x = x + g1 * self.self_attention(h, h)
        x = x + g2 * self.cross_attention(modulate(self.norms[1](x), s2, c2), context)
        return x + g3 * self.mlp(modulate(self.norms[2](x), s3, c3))


class DiT(nn.Module):
    """Predicts noise, the clean chunk or a velocity for action chunks (B, horizon, action_dim),
    conditioned on ``cond_tokens`` observed frames of ``cond_dim // cond_tokens`` entries each."""

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        cond_dim: int,
        cond_tokens: int,
        width: int = 128,
        depth: int = 4,
        heads: int = 4,
        mlp_ratio: int = 4,
        step_embed_dim: int = 64,
    ) -> None:
        super().__init__()
        if cond_dim % cond_tokens:
            raise ValueError(f"cond_dim must split into cond_tokens equal frames, got {cond_dim=}, {cond_tokens=}")
        self.cond_tokens = cond_tokens
        self.action_in = nn.Linear(action_dim, width)
        with torch.no_grad():  # fixed positions: follow from the config, not saved
            positions = SinusoidalStepEmbedding(width)(torch.arange(horizon))
        self.register_buffer("positions", positions, persistent=False)
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, width),
            nn.SiLU(),
            nn.Linear(width, width),
        )
        self.cond_in = nn.Linear(cond_dim // cond_tokens, width)
        self.cond_positions = nn.Parameter(torch.zeros(cond_tokens, width))
        self.cond_norm = nn.RMSNorm(width, eps=NORM_EPS)
        self.cond_pool = nn.Linear(cond_dim, width)
        self.blocks = nn.ModuleList(DiTBlock(width, heads, mlp_ratio) for _ in range(depth))
        self.final_norm = nn.RMSNorm(width, eps=NORM_EPS, elementwise_affine=False)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.action_out = nn.Linear(width, action_dim)
        self._initialize()

    def _initialize(self) -> None:
        """DiT's: Xavier linears with zero biases; adaLN-Zero modulations and the output layer at zero."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.cond_positions, std=0.02)
        for linear in self.step_encoder[1::2]:  # the step MLP
            nn.init.normal_(linear.weight, std=0.02)
        zeroed = [block.modulation[-1] for block in self.blocks] + [self.final_modulation[-1], self.action_out]
        for linear in zeroed:
            nn.init.zeros_(linear.weight)
            nn.init.zeros_(linear.bias)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        batch = sample.shape[0]
        timestep = torch.as_tensor(timestep, device=sample.device)
        if timestep.ndim == 0:
            timestep = timestep.expand(batch)
        tokens = self.action_in(sample) + self.positions
        frames = global_cond.reshape(batch, self.cond_tokens, -1)
        context = self.cond_norm(self.cond_in(frames) + self.cond_positions)
        conditioning = self.step_encoder(timestep) + self.cond_pool(global_cond)
        for block in self.blocks:
            tokens = block(tokens, conditioning, context)
        shift, scale = self.final_modulation(conditioning)[:, None].chunk(2, dim=-1)
        return self.action_out(modulate(self.final_norm(tokens), shift, scale))


def build_dit(config: DiffusionPolicyConfig) -> DiT:
    """The transformer of a policy's config: one condition token per observed frame."""
    return DiT(
        action_dim=config.act_dim,
        horizon=config.pred_horizon,
        cond_dim=config.global_cond_dim,
        cond_tokens=config.obs_horizon,
        width=config.dit_width,
        depth=config.dit_depth,
        heads=config.dit_heads,
        mlp_ratio=config.dit_mlp_ratio,
        step_embed_dim=config.diffusion_step_embed_dim,
    )
