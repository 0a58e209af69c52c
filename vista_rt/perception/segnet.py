"""The lightweight multi-scale finger-edge segmentation network (paper, "Physics-Aware
Encoding Engine").

Input: the wrist RGB-D frame resized to ``INPUT_HW`` (120×212 by default), 4 channels (RGB
in [0, 1], depth clipped to ``DEPTH_RANGE_M`` and scaled to [0, 1]). Output: per-pixel logits
of 3 classes at the input resolution: 0 background, 1 left-finger inner edge, 2 right-finger
inner edge.

* Front end: a 7×7 stride-2 convolution and two residual blocks with 5×5 / 3×3 kernels, each
  halving the resolution (1/8 of the input after three stages): fast downsampling with a
  large receptive field.
* Pyramid pooling module: the 1/8 features average-pooled to 1×1, 2×2 and 4×4 grids, each
  projected by a 1×1 convolution, upsampled and concatenated with the input features.
* Fire module (squeeze 1×1, expand 1×1 + 3×3): compresses the fused multi-scale features.
* A light decoder with skips from the 1/4 and 1/2 stages restores the edge detail.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hw.types import Float32Array, UInt8Array

N_CLASSES = 3
CLASS_NAMES = ("background", "left_edge", "right_edge")
INPUT_HW = (120, 212)
DEPTH_RANGE_M = 0.25


def _cbr(cin: int, cout: int, k: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ResidualDown(nn.Module):
    """Residual block that halves the resolution (``k``×``k`` then 3×3; 1×1 stride-2 shortcut)."""

    def __init__(self, cin: int, cout: int, k: int) -> None:
        super().__init__()
        self.a = _cbr(cin, cout, k, stride=2)
        self.b = nn.Sequential(nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout))
        self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=2, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.b(self.a(x)) + self.skip(x))


class PyramidPooling(nn.Module):
    """Average pools at several grid sizes, 1×1 projections, upsample, concatenate."""

    def __init__(self, cin: int, branch: int, bins: tuple[int, ...] = (1, 2, 4)) -> None:
        super().__init__()
        self.bins = bins
        self.proj = nn.ModuleList(_cbr(cin, branch, 1) for _ in bins)
        self.out_channels = cin + branch * len(bins)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        feats = [x]
        for b, proj in zip(self.bins, self.proj, strict=True):
            y = proj(F.adaptive_avg_pool2d(x, b))
            feats.append(F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False))
        return torch.cat(feats, dim=1)


class Fire(nn.Module):
    """SqueezeNet's Fire module: 1×1 squeeze, then parallel 1×1 and 3×3 expands."""

    def __init__(self, cin: int, squeeze: int, expand: int) -> None:
        super().__init__()
        self.squeeze = _cbr(cin, squeeze, 1)
        self.e1 = _cbr(squeeze, expand, 1)
        self.e3 = _cbr(squeeze, expand, 3)
        self.out_channels = 2 * expand

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.squeeze(x)
        return torch.cat([self.e1(s), self.e3(s)], dim=1)


class SegNet(nn.Module):
    """Stem + residual downsampling, pyramid pooling, Fire compression, skip decoder."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        c1, c2, c3 = width, int(width * 1.5), width * 3
        self.stem = _cbr(4, c1, 7, stride=2)  # 1/2
        self.down1 = ResidualDown(c1, c2, 5)  # 1/4
        self.down2 = ResidualDown(c2, c3, 3)  # 1/8
        self.ppm = PyramidPooling(c3, c3 // 4)
        self.fire = Fire(self.ppm.out_channels, c1, c2)
        self.dec4 = _cbr(self.fire.out_channels + c2, c2, 3)
        self.dec2 = _cbr(c2 + c1, c1, 3)
        self.head = nn.Conv2d(c1, N_CLASSES, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        f2 = self.stem(x)
        f4 = self.down1(f2)
        f8 = self.down2(f4)
        z = self.fire(self.ppm(f8))
        z = F.interpolate(z, size=f4.shape[-2:], mode="bilinear", align_corners=False)
        z = self.dec4(torch.cat([z, f4], dim=1))
        z = F.interpolate(z, size=f2.shape[-2:], mode="bilinear", align_corners=False)
        z = self.dec2(torch.cat([z, f2], dim=1))
        return F.interpolate(self.head(z), size=(h, w), mode="bilinear", align_corners=False)


def preprocess(color: UInt8Array, depth: Float32Array, hw: tuple[int, int] = INPUT_HW) -> Float32Array:
    """(H, W, 3) uint8 RGB + (H, W) metres -> (4, h, w) float32 network input at ``hw``."""
    import cv2

    if color.ndim != 3 or color.shape[2] != 3 or depth.shape != color.shape[:2]:
        raise ValueError(f"need (H, W, 3) colour and (H, W) depth of the same size, got {color.shape}, {depth.shape}")
    h, w = hw
    rgb = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) * np.float32(1.0 / 255.0)
    d = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    d = np.clip(d, 0.0, DEPTH_RANGE_M) * np.float32(1.0 / DEPTH_RANGE_M)
    out: Float32Array = np.concatenate([rgb.transpose(2, 0, 1), d[None].astype(np.float32)], axis=0)
    return out


def count_parameters(model: nn.Module) -> int:
    return sum(int(p.numel()) for p in model.parameters())
