"""Conditional 1-D UNet over the action sequence (Diffusion Policy / DP3 ``ConditionalUnet1D``).

Every residual block is modulated by FiLM: the condition ``[diffusion-step embedding, global
condition]`` goes through ``Mish -> Linear`` to a per-channel scale and bias applied after the
block's first convolution. Down path: two residual blocks per level and a stride-2 convolution
(except at the last level); two mid blocks; up path with skip connections and transposed
convolutions; a final Conv1d block and a 1x1 convolution back to the action dimension.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn


class SinusoidalEmbedding(nn.Module):
    freqs: Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"sinusoidal embedding dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        """(B,) -> (B, dim)."""
        arg = t.to(torch.float32)[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(groups, c_out)
        self.act = nn.Mish()

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.act(self.norm(self.conv(x)))
        return out


class FiLMResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block0 = ConvBlock(c_in, c_out, kernel, groups)
        self.block1 = ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual: nn.Module = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.block0(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(scale * h + bias)
        out: Tensor = h + self.residual(x)
        return out


class _Level(nn.Module):
    """Two FiLM residual blocks, then a resampling layer (or identity)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, resample: nn.Module) -> None:
        super().__init__()
        self.res0 = FiLMResBlock(c_in, c_out, cond_dim, kernel, groups)
        self.res1 = FiLMResBlock(c_out, c_out, cond_dim, kernel, groups)
        self.resample = resample

    def blocks(self, x: Tensor, cond: Tensor) -> Tensor:
        out: Tensor = self.res1(self.res0(x, cond), cond)
        return out

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        out: Tensor = self.resample(self.blocks(x, cond))
        return out


class ConditionalUnet1D(nn.Module):
    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (64, 128, 256),
        step_embed_dim: int = 128,
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        dims = [action_dim, *down_dims]
        if len(down_dims) < 1:
            raise ValueError("the UNet needs at least one level (down_dims)")
        for d in down_dims:
            if d % n_groups:
                raise ValueError(f"UNet width {d} is not a multiple of n_groups ({n_groups})")
        self.step_embed = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        levels = list(itertools.pairwise(dims))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            resample = nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity()
            self.down.append(_Level(c_in, c_out, cond_dim, kernel_size, n_groups, resample))
        mid = down_dims[-1]
        self.mid = _Level(mid, mid, cond_dim, kernel_size, n_groups, nn.Identity())
        self.up = nn.ModuleList()
        # as in Diffusion Policy: every up level upsamples; the first level's skip is left unused
        for c_in, c_out in reversed(levels[1:]):
            upsample = nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            self.up.append(_Level(2 * c_out, c_in, cond_dim, kernel_size, n_groups, upsample))
        self.final = nn.Sequential(
            ConvBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )
        self.downsamples = len(levels) - 1

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        """``sample`` (B, horizon, action_dim), ``timestep`` (B,) or scalar, ``global_cond``
        (B, global_cond_dim) -> (B, horizon, action_dim)."""
        x = sample.transpose(1, 2)
        t = timestep.reshape(-1).expand(x.shape[0]) if timestep.numel() == 1 else timestep
        cond = torch.cat([self.step_embed(t), global_cond], dim=-1)
        skips: list[Tensor] = []
        for module in self.down:
            level = cast(_Level, module)
            x = level.blocks(x, cond)
            skips.append(x)
            x = level.resample(x)
        x = self.mid(x, cond)
        for up in self.up:
            x = up(torch.cat([x, skips.pop()], dim=1), cond)
        out: Tensor = self.final(x).transpose(1, 2)
        return out
