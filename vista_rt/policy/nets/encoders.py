"""DP3's observation encoders: a PointNet-style point-cloud encoder and the state MLP.

Point encoder (DP3 ``PointNetEncoderXYZ``): a per-point MLP ``C -> 64 -> 128 -> 256`` with
LayerNorm and ReLU after every layer, a max-pool over the points, then ``Linear -> out`` and a
LayerNorm. State MLP (DP3 ``state_mlp_size = (64, 64)``): ``Linear -> ReLU -> Linear``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


class PointEncoder(nn.Module):
    def __init__(self, in_channels: int, out_dim: int = 64, hidden: Sequence[int] = (64, 128, 256)) -> None:
        super().__init__()
        if in_channels < 1 or out_dim < 1 or not hidden:
            raise ValueError(f"point encoder needs in_channels, out_dim >= 1 and hidden layers, got {in_channels}")
        layers: list[nn.Module] = []
        prev = in_channels
        for width in hidden:
            layers += [nn.Linear(prev, width), nn.LayerNorm(width), nn.ReLU()]
            prev = width
        self.mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))
        self.in_channels = in_channels
        self.out_dim = out_dim

    def forward(self, points: Tensor) -> Tensor:
        """(..., P, C) -> (..., out_dim)."""
        per_point = self.mlp(points)
        pooled = torch.amax(per_point, dim=-2)
        out: Tensor = self.projection(pooled)
        return out


class StateEncoder(nn.Module):
    def __init__(self, in_dim: int, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("state MLP needs at least one layer")
        layers: list[nn.Module] = []
        prev = in_dim
        for i, width in enumerate(hidden):
            layers.append(nn.Linear(prev, width))
            if i < len(hidden) - 1:
                layers.append(nn.ReLU())
            prev = width
        self.mlp = nn.Sequential(*layers)
        self.out_dim = prev

    def forward(self, state: Tensor) -> Tensor:
        out: Tensor = self.mlp(state)
        return out
