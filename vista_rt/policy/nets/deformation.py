"""Deformation (VDF) encoders and the energy gate (paper, "Deformation-Augmented Policy Network").

:class:`SpatioTemporalEncoder`: a 1-D CNN over the N sample points of each VDF frame (4
channels ``dxL, dzL, dxR, dzR``), adaptive max and average pooling fused by a linear layer, then
a temporal Transformer over the window with learned positional embeddings and a learnable
readout token prepended (``X_in = [x_readout, f_1 + p_1, ..., f_T + p_T]``); the readout
token's output, projected, is ``f_def``.

:class:`FlatMLPEncoder` (VISTA-MLP): an MLP over the flattened window.

:class:`EnergyGate`: ``f~_def = c_t * f_def + (1 - c_t) * e_neutral`` with a learnable
``e_neutral``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

VDF_CHANNELS = 4


class SpatioTemporalEncoder(nn.Module):
    def __init__(
        self,
        n_points: int,
        window: int,
        out_dim: int = 64,
        channels: tuple[int, int] = (32, 64),
        d_model: int = 64,
        heads: int = 4,
        layers: int = 2,
    ) -> None:
        super().__init__()
        if n_points < 1 or window < 1:
            raise ValueError(f"VDF encoder needs n_points, window >= 1, got {n_points}, {window}")
        if d_model % heads:
            raise ValueError(f"VDF transformer width {d_model} is not a multiple of its heads ({heads})")
        c1, c2 = channels
        self.cnn = nn.Sequential(
            nn.Conv1d(VDF_CHANNELS, c1, 3, padding=1),
            nn.GELU(),
            nn.Conv1d(c1, c2, 3, padding=1),
            nn.GELU(),
        )
        self.max_pool = nn.AdaptiveMaxPool1d(1)
        self.avg_pool = nn.AdaptiveAvgPool1d(1)
        self.fuse = nn.Sequential(nn.Linear(2 * c2, d_model), nn.LayerNorm(d_model))
        self.positions = nn.Parameter(torch.zeros(1, window, d_model))
        self.readout = nn.Parameter(torch.zeros(1, 1, d_model))
        nn.init.normal_(self.positions, std=0.02)
        nn.init.normal_(self.readout, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d_model, heads, dim_feedforward=2 * d_model, dropout=0.0, batch_first=True, norm_first=True
        )
        self.transformer = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, out_dim))
        self.n_points = n_points
        self.window = window
        self.out_dim = out_dim

    def frame_features(self, vdf: Tensor) -> Tensor:
        """(B, T, N, 4) -> the fused spatial embedding of each frame (B, T, d_model)."""
        b, t, n, c = vdf.shape
        h = self.cnn(vdf.reshape(b * t, n, c).transpose(1, 2))
        pooled = torch.cat([self.max_pool(h), self.avg_pool(h)], dim=1).squeeze(-1)
        out: Tensor = self.fuse(pooled).reshape(b, t, -1)
        return out

    def forward(self, vdf: Tensor) -> Tensor:
        """(B, T, N, 4) -> f_def (B, out_dim)."""
        if vdf.shape[1:] != (self.window, self.n_points, VDF_CHANNELS):
            raise ValueError(
                f"VDF window of shape {tuple(vdf.shape[1:])}, the encoder expects "
                f"({self.window}, {self.n_points}, {VDF_CHANNELS})"
            )
        frames = self.frame_features(vdf) + self.positions
        tokens = torch.cat([self.readout.expand(frames.shape[0], -1, -1), frames], dim=1)
        out: Tensor = self.head(self.transformer(tokens)[:, 0])
        return out


class FlatMLPEncoder(nn.Module):
    """VISTA-MLP: the VDF window flattened, through ``Linear -> ReLU -> Linear -> ReLU -> Linear``."""

    def __init__(self, n_points: int, window: int, out_dim: int = 64, hidden: int = 128) -> None:
        super().__init__()
        self.n_points = n_points
        self.window = window
        self.mlp = nn.Sequential(
            nn.Linear(window * n_points * VDF_CHANNELS, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, out_dim),
        )
        self.out_dim = out_dim

    def forward(self, vdf: Tensor) -> Tensor:
        if vdf.shape[1:] != (self.window, self.n_points, VDF_CHANNELS):
            raise ValueError(
                f"VDF window of shape {tuple(vdf.shape[1:])}, the encoder expects "
                f"({self.window}, {self.n_points}, {VDF_CHANNELS})"
            )
        out: Tensor = self.mlp(vdf.flatten(1))
        return out


class EnergyGate(nn.Module):
    """``f~ = c * f + (1 - c) * e_neutral``; ``c`` (B,) or (B, 1) is the newest contact confidence."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.neutral = nn.Parameter(torch.zeros(dim))
        nn.init.normal_(self.neutral, std=0.02)

    def forward(self, feature: Tensor, c: Tensor) -> Tensor:
        c = c.reshape(-1, 1).to(feature.dtype)
        out: Tensor = c * feature + (1.0 - c) * self.neutral
        return out
