"""TDF-DM's tactile branch: a small CNN over the visuo-tactile pad image (RGB, 0-1)."""

from __future__ import annotations

from torch import Tensor, nn


class TactileEncoder(nn.Module):
    def __init__(self, out_dim: int = 64, channels: tuple[int, int, int] = (16, 32, 64)) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.cnn = nn.Sequential(
            nn.Conv2d(3, c1, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Sequential(nn.Linear(c3, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, image: Tensor) -> Tensor:
        """(..., 3, H, W) in 0-1 -> (..., out_dim)."""
        lead = image.shape[:-3]
        if image.shape[-3] != 3:
            raise ValueError(f"tactile image must have 3 channels first (..., 3, H, W), got {tuple(image.shape)}")
        out: Tensor = self.head(self.cnn(image.reshape(-1, *image.shape[-3:])))
        return out.reshape(*lead, -1)
