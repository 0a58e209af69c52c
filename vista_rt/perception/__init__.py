"""Perception: from wrist observations (or simulator ground truth) to the Visual Deformation
Field and its energy-gated contact confidence.

* :mod:`vista_rt.perception.base` -- the :class:`Perception` protocol and its output.
* :mod:`vista_rt.perception.vdf` -- VDF sampling along the fingers and depth completion.
* :mod:`vista_rt.perception.energy` -- the paper's Energy Aggregation Denoising.
* :mod:`vista_rt.perception.oracle` -- sim-only perception from ground-truth edges.
"""

from vista_rt.perception.base import Perception, PerceptionOutput, TrackerStatus
from vista_rt.perception.energy import EnergyGate, EnergyReading, raw_confidence, spatial_energy
from vista_rt.perception.vdf import fill_missing, sample_vdf

__all__ = [
    "EnergyGate",
    "EnergyReading",
    "Perception",
    "PerceptionOutput",
    "TrackerStatus",
    "fill_missing",
    "raw_confidence",
    "sample_vdf",
    "spatial_energy",
]
