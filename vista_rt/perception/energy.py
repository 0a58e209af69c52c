"""Energy Aggregation Denoising (paper, section "Energy Aggregation Denoising Mechanism").

* ``E_spatial,t = (1/N) * sum_i ReLU(||d_i,t||_2 - tau_noise)``  (Eq. spatial energy)
* ``c_raw,t = 1 / (1 + exp(-k (E_spatial,t - E_mid)))``        (Eq. sigmoid confidence)
* ``c_t = alpha * c_raw,t + (1 - alpha) * c_{t-1}``, ``c_0 = 0``  (Eq. EMA)

``d_i`` is the 4-vector ``[dxL, dzL, dxR, dzR]`` of sampling index ``i``. The ReLU is a dead
zone for per-point noise; averaging over the field suppresses isolated outliers; the EMA
bridges momentary occlusions. While the tracker is degraded or lost, :meth:`EnergyGate.decay`
feeds ``c_raw = 0`` so that the confidence falls toward the non-contact state instead of
holding a stale value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vista_rt.config import EnergyConfig


@dataclass(frozen=True, slots=True)
class EnergyReading:
    """``energy`` is ``E_spatial`` in metres (NaN when unknown, see :meth:`EnergyGate.decay`)."""

    energy: float
    c_raw: float
    c: float


def _as_vdf(vdf: npt.ArrayLike) -> npt.NDArray[np.float64]:
    arr = np.asarray(vdf, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] < 1:
        raise ValueError(f"VDF must have shape (N, 4) with N >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("VDF contains NaN or infinite values; fill missing entries first (vdf.fill_missing)")
    return arr


def spatial_energy(vdf: npt.ArrayLike, tau: float) -> float:
    """Mean over sampling points of ``ReLU(||d_i||_2 - tau)``; ``vdf`` is ``(N, 4)``."""
    if not math.isfinite(tau) or tau < 0:
        raise ValueError(f"tau_noise must be a finite number >= 0, got {tau!r}")
    arr = _as_vdf(vdf)
    norms = np.linalg.norm(arr, axis=1)
    return float(np.mean(np.maximum(norms - tau, 0.0)))


def raw_confidence(energy: float, e_mid: float, k: float) -> float:
    """``1 / (1 + exp(-k (E - E_mid)))`` without overflow for any finite argument."""
    x = k * (energy - e_mid)
    if math.isnan(x):
        raise ValueError(f"raw_confidence needs finite inputs, got energy={energy!r}, e_mid={e_mid!r}, k={k!r}")
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))  # exp of a non-positive number cannot overflow
    ex = math.exp(x)
    return ex / (1.0 + ex)


class EnergyGate:
    """Stateful ``VDF -> (E_spatial, c_raw, c_t)`` with the paper's EMA."""

    def __init__(self, cfg: EnergyConfig) -> None:
        self.cfg = cfg
        self._c = 0.0

    @property
    def c(self) -> float:
        """The current smoothed confidence ``c_t``."""
        return self._c

    def reset(self) -> None:
        """Back to ``c_0 = 0`` (start of an episode)."""
        self._c = 0.0

    def _ema(self, c_raw: float) -> float:
        a = self.cfg.alpha
        self._c = a * c_raw + (1.0 - a) * self._c
        return self._c

    def update(self, vdf: npt.ArrayLike) -> EnergyReading:
        energy = spatial_energy(vdf, self.cfg.tau_noise)
        c_raw = raw_confidence(energy, self.cfg.e_mid, self.cfg.k)
        return EnergyReading(energy=energy, c_raw=c_raw, c=self._ema(c_raw))

    def decay(self) -> EnergyReading:
        """One step with ``c_raw = 0`` (tracker degraded or lost); the energy is unknown (NaN)."""
        return EnergyReading(energy=math.nan, c_raw=0.0, c=self._ema(0.0))
