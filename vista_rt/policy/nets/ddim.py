"""DDIM (Song et al. 2021) for a denoiser that predicts the clean sample, as DP3 configures
diffusers' ``DDIMScheduler``: ``squaredcos_cap_v2`` betas, ``prediction_type = "sample"``,
``clip_sample = True`` (range 1), ``set_alpha_to_one = True``, ``steps_offset = 0``,
"leading" timestep spacing, eta = 0.

Betas (Nichol & Dhariwal 2021): ``beta_i = min(1 - abar((i + 1) / T) / abar(i / T), 0.999)``
with ``abar(t) = cos((t + 0.008) / 1.008 * pi / 2) ** 2``; ``alphas_cumprod = cumprod(1 - beta)``.

One step from ``t`` to ``t' = t - T // n``: the model's ``x0`` is taken as is for the noise
estimate ``eps = (x_t - sqrt(a_t) x0) / sqrt(1 - a_t)``, then clipped to [-1, 1] (the
normalised training range), and ``x_t' = sqrt(a_t') x0 + sqrt(1 - a_t') eps`` with
``a_t' = 1`` past the first step. The last step therefore returns the clipped ``x0``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def squaredcos_cap_v2_betas(num_train_timesteps: int, max_beta: float = 0.999) -> Tensor:
    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    n = num_train_timesteps
    betas = [min(1.0 - abar((i + 1) / n) / abar(i / n), max_beta) for i in range(n)]
    return torch.tensor(betas, dtype=torch.float32)


class DDIMScheduler(nn.Module):
    def __init__(self, num_train_timesteps: int = 100, clip_sample: bool = True, clip_range: float = 1.0) -> None:
        super().__init__()
        if num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
        betas = squaredcos_cap_v2_betas(num_train_timesteps)
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, dim=0), persistent=False)
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        self.clip_range = clip_range

    alphas_cumprod: Tensor

    def timesteps(self, num_inference_steps: int) -> list[int]:
        """The inference timesteps, newest first ("leading" spacing: 90, 80, ..., 0 for 10 of 100)."""
        if not 1 <= num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, {self.num_train_timesteps}], got {num_inference_steps}"
            )
        ratio = self.num_train_timesteps // num_inference_steps
        return [i * ratio for i in reversed(range(num_inference_steps))]

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Forward diffusion ``sqrt(a_t) x0 + sqrt(1 - a_t) noise``; ``t`` (B,) integer timesteps."""
        a = self.alphas_cumprod[t].to(x0.dtype).reshape(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1.0 - a).sqrt() * noise

    def step(self, x0: Tensor, t: int, sample: Tensor, num_inference_steps: int) -> Tensor:
        """One deterministic DDIM update from timestep ``t`` given the predicted clean sample."""
        prev = t - self.num_train_timesteps // num_inference_steps
        a_t = self.alphas_cumprod[t]
        a_prev = self.alphas_cumprod[prev] if prev >= 0 else torch.ones((), device=a_t.device)
        eps = (sample - a_t.sqrt() * x0) / (1.0 - a_t).sqrt()
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_range, self.clip_range)
        return a_prev.sqrt() * x0 + (1.0 - a_prev).sqrt() * eps
