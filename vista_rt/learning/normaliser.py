"""The normaliser of a learned policy: per-channel affine maps ``y = (x - center) / half``
stored as buffers inside the model (so a checkpoint carries them), fitted on the training split.

* ``action`` and ``state``: min-max to [-1, 1] over the training rows, with a floor on each
  dimension's half-range in physical units (:data:`ACTION_FLOOR`, :data:`STATE_FLOOR`). DP3's
  normaliser leaves a dimension whose range is below 1e-4 unscaled, which silently turns
  millimetre-sized gripper increments into noise; a floor in physical units scales every dimension
  and keeps a truly constant one (the tool's fixed rotation) at its value. ``clip_sample`` clips
  the denoised actions to [-1, 1], i.e. to the training range: an absolute gripper width outside
  the widths seen in training cannot be produced, which is the point the paper makes for
  relative increments.
* ``point_cloud`` / ``wrist_point_cloud``: xyz min-max per axis (floor 1 cm); colour unchanged.
* ``vdf``: symmetric per channel, ``half = max |d|`` (floor 0.1 mm) and ``center = 0``, so zero
  deformation stays zero.
* ``c_t`` and tactile images are already in [0, 1] and are not normalised.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

# half-range floors: x, y, z (m), rx, ry, rz (rad), gripper (m)
STATE_FLOOR = (1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-3)
ACTION_FLOOR_ABSOLUTE = STATE_FLOOR
ACTION_FLOOR_RELATIVE = (1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-5)  # increments: 0.01 mm
CLOUD_XYZ_FLOOR = 1e-2
VDF_FLOOR = 1e-4


@dataclass(frozen=True)
class FieldStats:
    center: npt.NDArray[np.float64]
    half: npt.NDArray[np.float64]
    lo: npt.NDArray[np.float64]  # observed training minimum (for the record)
    hi: npt.NDArray[np.float64]

    def to_json(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in ("center", "half", "lo", "hi")}

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> FieldStats:
        try:
            return FieldStats(*(np.asarray(d[k], dtype=np.float64).reshape(-1) for k in ("center", "half", "lo", "hi")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"normaliser stats need center, half, lo, hi lists: {exc}") from exc


def minmax_stats(x: npt.ArrayLike, floor: npt.ArrayLike) -> FieldStats:
    """Min-max over every axis but the last, with a floor on the half-range."""
    a = np.asarray(x, dtype=np.float64)
    flat = a.reshape(-1, a.shape[-1])
    if flat.shape[0] == 0:
        raise ValueError("cannot fit a normaliser on no data")
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    floor_arr = np.broadcast_to(np.asarray(floor, dtype=np.float64), lo.shape)
    return FieldStats((lo + hi) / 2, np.maximum((hi - lo) / 2, floor_arr), lo, hi)


def symmetric_stats(x: npt.ArrayLike, floor: float) -> FieldStats:
    a = np.asarray(x, dtype=np.float64)
    flat = a.reshape(-1, a.shape[-1])
    if flat.shape[0] == 0:
        raise ValueError("cannot fit a normaliser on no data")
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    half = np.maximum(np.maximum(np.abs(lo), np.abs(hi)), floor)
    return FieldStats(np.zeros_like(lo), half, lo, hi)


def cloud_stats(x: npt.ArrayLike) -> FieldStats:
    """xyz min-max (floor 1 cm); any further channels (colour) pass unchanged."""
    a = np.asarray(x, dtype=np.float32)
    channels = a.shape[-1]
    xyz = minmax_stats(a[..., :3].reshape(-1, 3), CLOUD_XYZ_FLOOR)
    extra = channels - 3
    flat = a.reshape(-1, channels)
    return FieldStats(
        np.concatenate([xyz.center, np.zeros(extra)]),
        np.concatenate([xyz.half, np.ones(extra)]),
        flat.min(axis=0).astype(np.float64),
        flat.max(axis=0).astype(np.float64),
    )


class _Affine(nn.Module):
    center: Tensor
    span: Tensor  # the half-range

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("center", torch.zeros(dim))
        self.register_buffer("span", torch.ones(dim))


class Normaliser(nn.Module):
    """Per-field affine maps over the last dimension. ``fields``: name -> channel count."""

    def __init__(self, fields: Mapping[str, int]) -> None:
        super().__init__()
        self.fields = nn.ModuleDict({name: _Affine(dim) for name, dim in fields.items()})

    def _field(self, name: str) -> _Affine:
        if name not in self.fields:
            raise KeyError(f"the normaliser has no field {name!r} (fields: {', '.join(self.fields)})")
        f = self.fields[name]
        if not isinstance(f, _Affine):
            raise TypeError(f"normaliser field {name!r} is not an affine map")
        return f

    def normalise(self, name: str, x: Tensor) -> Tensor:
        f = self._field(name)
        return (x - f.center) / f.span

    def unnormalise(self, name: str, y: Tensor) -> Tensor:
        f = self._field(name)
        return y * f.span + f.center

    def set_stats(self, stats: Mapping[str, FieldStats]) -> None:
        missing = [n for n in self.fields if n not in stats]
        if missing:
            raise ValueError(f"normaliser stats lack fields: {', '.join(missing)}")
        for name in self.fields:
            f, s = self._field(name), stats[name]
            if s.center.shape != tuple(f.center.shape) or s.half.shape != tuple(f.span.shape):
                raise ValueError(
                    f"normaliser field {name!r}: stats of {s.center.shape[0]} channels, expected {f.center.shape[0]}"
                )
            if not np.all(np.isfinite(s.center)) or not np.all(s.half > 0):
                raise ValueError(f"normaliser field {name!r}: center must be finite and half > 0")
            with torch.no_grad():
                f.center.copy_(torch.as_tensor(s.center, dtype=torch.float32))
                f.span.copy_(torch.as_tensor(s.half, dtype=torch.float32))
