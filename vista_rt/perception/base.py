"""The perception contract shared by the oracle and the vision pipeline."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from hw.types import Float32Array, GripperState, RGBDFrame

VDF_CHANNELS = 4  # [dxL, dzL, dxR, dzR]


class TrackerStatus(enum.Enum):
    """How far the finger-edge estimate can be trusted.

    ``TRACK``: both edges found this frame. ``DEGRADED``: partly occluded or filled in from
    neighbours; the VDF is usable but its confidence decays. ``LOST``: no edges; the VDF is
    not valid. ``ORACLE``: simulator ground truth (sim only).
    """

    TRACK = "track"
    DEGRADED = "degraded"
    LOST = "lost"
    ORACLE = "oracle"


@dataclass(frozen=True, slots=True)
class PerceptionOutput:
    """One perception result.

    ``vdf`` is float32 ``(N, 4)`` metres ``[dxL, dzL, dxR, dzR]`` in the gripper-root frame,
    ``energy`` is ``E_spatial`` (m), ``c_raw`` the sigmoid confidence and ``c_t`` its EMA.
    ``valid`` is False when the VDF must not be used (tracker lost); ``c_t`` is then decayed.
    """

    t_capture: float
    seq: int
    vdf: Float32Array
    energy: float
    c_raw: float
    c_t: float
    status: TrackerStatus
    valid: bool


@runtime_checkable
class Perception(Protocol):
    """``process`` is called once per perception tick with the newest wrist frame (None when
    the frame is missing) and the gripper state nearest to it; ``reset`` starts an episode."""

    name: str

    def process(self, wrist: RGBDFrame | None, gripper: GripperState, t: float) -> PerceptionOutput: ...

    def reset(self) -> None: ...
