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
import torch.nn.functional as F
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


# ---------------------------------------------------------------------------- inference path
#
# At batch 1 on a CPU the UNet's time goes to aten's convolution at these lengths (16, 8, 4),
# which runs well below the matrix product it wraps, and to the FiLM products that read their
# weights at every denoising step. The inference form computes the same function (up to float
# rounding, tested) with less of both:
#
# * FiLM: ``Linear(Mish(cat[step_embed(t), g]))`` splits into a step part and a condition part
#   (Mish is elementwise). Both are computed once per action chunk, for every block and every
#   inference timestep (two matrix products per block), so that a step reads no FiLM weight;
# * every convolution is one matrix product on an unfolded view (im2col), the weight read in
#   place; a transposed convolution is a product and a col2im ``fold``;
# * optionally the step is compiled (``torch.compile``, Inductor's C++ backend), which fuses the
#   GroupNorm / Mish / FiLM / residual element-wise work around the products into a few kernels.


def _product(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``x @ weight.T + bias``; ``x`` (M, K), ``weight`` (N, K)."""
    return x @ weight.t() if bias is None else torch.addmm(bias, x, weight.t())


class _Conv:
    """A Conv1d as one product on the unfolded input; ``x`` (B, C, L) -> (B, C_out, L_out)."""

    def __init__(self, conv: nn.Conv1d) -> None:
        self.k, self.s = conv.kernel_size[0], conv.stride[0]
        self.p = cast(tuple[int], conv.padding)[0]
        self.c_out = conv.out_channels
        self.weight = conv.weight.reshape(conv.out_channels, -1)  # (C_out, C_in * k): a view
        self.bias = conv.bias

    def __call__(self, x: Tensor) -> Tensor:
        b, c, n = x.shape
        if self.k == 1 and self.s == 1 and self.p == 0:
            cols = x.transpose(1, 2).reshape(b * n, c)
        else:
            if self.p:
                x = F.pad(x, (self.p, self.p))
            u = x.unfold(2, self.k, self.s)  # (B, C, L_out, k): channel-major like the weight
            n = u.shape[2]
            cols = u.permute(0, 2, 1, 3).reshape(b * n, c * self.k)
        return _product(cols, self.weight, self.bias).view(b, n, self.c_out).transpose(1, 2)


class _ConvTranspose:
    """A ConvTranspose1d as a product (every input position's k output taps) and a ``fold``."""

    def __init__(self, conv: nn.ConvTranspose1d) -> None:
        self.k, self.s = conv.kernel_size[0], conv.stride[0]
        self.p = cast(tuple[int], conv.padding)[0]
        self.extra = conv.output_padding[0]
        self.c_out = conv.out_channels
        self.weight = conv.weight.reshape(conv.in_channels, self.c_out * self.k).t()  # (C_out * k, C_in)
        self.bias = conv.bias

    def __call__(self, x: Tensor) -> Tensor:
        b, c, n = x.shape
        cols = _product(x.transpose(1, 2).reshape(b * n, c), self.weight, None).view(b, n, -1).transpose(1, 2)
        n_out = (n - 1) * self.s - 2 * self.p + self.k + self.extra
        y = F.fold(cols, (1, n_out), (1, self.k), padding=(0, self.p), stride=(1, self.s)).view(b, self.c_out, n_out)
        return y if self.bias is None else y + self.bias[None, :, None]


def _layer(module: nn.Module) -> _Conv | _ConvTranspose | nn.Module:
    if isinstance(module, nn.ConvTranspose1d):
        return _ConvTranspose(module)
    if isinstance(module, nn.Conv1d):
        return _Conv(module)
    return module  # Identity


class _PackedConvBlock:
    def __init__(self, block: ConvBlock) -> None:
        self.conv = _Conv(block.conv)
        self.norm = block.norm

    def __call__(self, x: Tensor) -> Tensor:
        return F.mish(self.norm(self.conv(x)))


class _PackedRes:
    def __init__(self, block: FiLMResBlock) -> None:
        self.block0 = _PackedConvBlock(block.block0)
        self.block1 = _PackedConvBlock(block.block1)
        self.residual = _layer(block.residual)
        self.film = cast(nn.Linear, block.film[1])

    def __call__(self, x: Tensor, film: Tensor) -> Tensor:
        """``film`` (B, 2 * c_out): this block's FiLM scale and bias at the current step."""
        scale, bias = film[:, :, None].chunk(2, dim=1)
        h = self.block1(scale * self.block0(x) + bias)
        res: Tensor = self.residual(x)
        return h + res


class PackedUnet:
    """A :class:`ConditionalUnet1D`'s inference form (see above), built on the module's own
    parameters (views, no copy); :meth:`chunk` fixes the condition of one action chunk.
    ``compiled``: the step goes through ``torch.compile`` (the first call per batch size
    compiles: about a minute on 2 cores, seconds from Inductor's on-disk cache)."""

    def __init__(self, unet: ConditionalUnet1D, compiled: bool = False) -> None:
        self.unet = unet
        self.compiled = compiled
        levels = [cast(_Level, m) for m in unet.down]
        ups = [cast(_Level, m) for m in unet.up]
        mid = unet.mid
        self.down = [(_PackedRes(lv.res0), _PackedRes(lv.res1)) for lv in levels]
        self.down_resample = [_layer(lv.resample) for lv in levels]
        self.mid = (_PackedRes(mid.res0), _PackedRes(mid.res1))
        self.up = [(_PackedRes(lv.res0), _PackedRes(lv.res1)) for lv in ups]
        self.up_resample = [_layer(lv.resample) for lv in ups]
        self.head = _PackedConvBlock(cast(ConvBlock, unet.final[0]))
        self.out = _Conv(cast(nn.Conv1d, unet.final[1]))
        self.blocks = [r for pair in [*self.down, self.mid, *self.up] for r in pair]
        self.step = torch.compile(self._step, dynamic=False, fullgraph=True) if compiled else self._step

    def _step(self, sample: Tensor, films: list[Tensor]) -> Tensor:
        """``sample`` (B, horizon, action_dim), ``films[i]`` (B, 2 c_i) -> the predicted clean sample."""
        film = iter(films)
        x = sample.transpose(1, 2)
        skips: list[Tensor] = []
        for (r0, r1), resample in zip(self.down, self.down_resample, strict=True):
            x = r1(r0(x, next(film)), next(film))
            skips.append(x)
            x = resample(x)
        x = self.mid[1](self.mid[0](x, next(film)), next(film))
        for (r0, r1), resample in zip(self.up, self.up_resample, strict=True):
            x = torch.cat([x, skips.pop()], dim=1)
            x = resample(r1(r0(x, next(film)), next(film)))
        out: Tensor = self.out(self.head(x)).transpose(1, 2)
        return out

    def chunk(self, global_cond: Tensor, timesteps: Sequence[int]) -> ChunkDenoiser:
        return ChunkDenoiser(self, global_cond, timesteps)


class ChunkDenoiser:
    """The UNet with its condition fixed for one action chunk: ``denoiser(x, k)`` is
    ``unet(x, timesteps[k], global_cond)`` for the timesteps given at construction."""

    def __init__(self, packed: PackedUnet, global_cond: Tensor, timesteps: Sequence[int]) -> None:
        self.packed = packed
        t = torch.tensor(list(timesteps), dtype=torch.long, device=global_cond.device)
        step = F.mish(packed.unet.step_embed(t))  # (T, E)
        g = F.mish(global_cond)  # (B, G)
        e = step.shape[1]
        # film[i]: (T, B, 2 c_i), block i's FiLM scale and bias at every inference timestep
        self.film: list[Tensor] = []
        for block in packed.blocks:
            w = block.film.weight
            part_t = step @ w[:, :e].t()  # (T, 2c)
            part_g = torch.addmm(block.film.bias, g, w[:, e:].t())  # (B, 2c)
            self.film.append(part_t[:, None, :] + part_g[None, :, :])

    def __call__(self, sample: Tensor, k: int) -> Tensor:
        """``sample`` (B, horizon, action_dim) at ``timesteps[k]`` -> the predicted clean sample."""
        out: Tensor = self.packed.step(sample, [f[k] for f in self.film])
        return out
