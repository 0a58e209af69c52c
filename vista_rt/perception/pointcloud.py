"""Depth back-projection and workspace cropping (global point clouds for DP3 and the experts)."""

from __future__ import annotations

import numpy as np

from hw.types import FloatArray


def backproject(depth: np.ndarray, K: FloatArray, T_parent_cam: FloatArray, stride: int = 1) -> FloatArray:
    """Valid depth pixels (metres, 0 = invalid) -> (P, 3) points in the camera's parent frame."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {depth.shape}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    d = depth[::stride, ::stride].astype(np.float64)
    h, w = d.shape
    v, u = np.mgrid[0:h, 0:w]
    u = u * stride
    v = v * stride
    ok = d > 0
    z = d[ok]
    x = (u[ok] - K[0, 2]) * z / K[0, 0]
    y = (v[ok] - K[1, 2]) * z / K[1, 1]
    pts = np.stack([x, y, z], axis=1)
    out: FloatArray = pts @ T_parent_cam[:3, :3].T + T_parent_cam[:3, 3]
    return out


def crop(points: FloatArray, lo: FloatArray | tuple[float, ...], hi: FloatArray | tuple[float, ...]) -> FloatArray:
    """Points inside the axis-aligned box [lo, hi]."""
    lo_a = np.asarray(lo, dtype=np.float64)
    hi_a = np.asarray(hi, dtype=np.float64)
    keep = np.all((points >= lo_a) & (points <= hi_a), axis=1)
    out: FloatArray = points[keep]
    return out
