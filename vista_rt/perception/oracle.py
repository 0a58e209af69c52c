"""Oracle perception: the VDF computed from the simulator's ground-truth finger edges.

SIM ONLY. It reads :meth:`edge_ground_truth` of the simulated world, which no real robot
has; the config refuses ``perception.mode: oracle`` with a real HAL and the service must not
build it then. It is the reference the vision pipeline is measured against and the
perception used by the foundation's end-to-end runs. The policy never sees ground truth:
only the VDF and its energy-gated confidence, exactly as the vision pipeline produces them.
"""

from __future__ import annotations

from typing import Protocol

from hw.types import EdgeGroundTruth, GripperState, RGBDFrame
from vista_rt.config import EnergyConfig
from vista_rt.perception.base import PerceptionOutput, TrackerStatus
from vista_rt.perception.energy import EnergyGate
from vista_rt.perception.vdf import fill_missing, sample_vdf


class GroundTruthSource(Protocol):
    """What the oracle needs from the simulated world (``hw.sim.world``)."""

    def edge_ground_truth(self) -> EdgeGroundTruth: ...


class OraclePerception:
    """:class:`vista_rt.perception.base.Perception` from simulator ground truth (sim only)."""

    name = "oracle"

    def __init__(self, world: GroundTruthSource, n_points: int, energy: EnergyConfig) -> None:
        if n_points < 2:
            raise ValueError(f"n_points must be >= 2, got {n_points}")
        self._world = world
        self.n_points = int(n_points)
        self._gate = EnergyGate(energy)
        self._seq = 0

    def reset(self) -> None:
        self._gate.reset()
        self._seq = 0

    def process(self, wrist: RGBDFrame | None, gripper: GripperState, t: float) -> PerceptionOutput:
        """Ground-truth VDF at the world's current time; ``wrist`` and ``t`` are not needed.

        ``t_capture`` is the ground truth's own timestamp, so staleness checks see the
        simulator's time, not the call time.
        """
        gt = self._world.edge_ground_truth()
        vdf = fill_missing(sample_vdf(gt.left, gt.right, gt.left_rest, gt.right_rest, self.n_points))
        reading = self._gate.update(vdf)
        seq = self._seq
        self._seq += 1
        return PerceptionOutput(
            t_capture=float(gt.t_host),
            seq=seq,
            vdf=vdf,
            energy=reading.energy,
            c_raw=reading.c_raw,
            c_t=reading.c,
            status=TrackerStatus.ORACLE,
            valid=True,
        )
