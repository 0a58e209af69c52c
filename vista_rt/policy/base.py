"""The policy slot.

A policy sees an :class:`Observation` window assembled from the runtime's ring buffers and
returns an :class:`ActionChunk`: absolute TCP targets for the arm and *relative* gripper
increments, each stamped with the clock time at which it is due. The actuation task superposes
each increment onto the gripper opening measured at execution time (the paper's relative
action space), drops actions whose time has passed, and passes everything through the safety
guard. Learned policies (DP3 backbone + VDF encoder) and scripted controllers fill the same slot.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from hw.types import ArmState, FloatArray, GripperState, RGBDFrame
from vista_rt.perception.base import PerceptionOutput


@dataclass(slots=True)
class CameraView:
    """A camera frame with the geometry needed to back-project it."""

    frame: RGBDFrame
    K: FloatArray  # 3x3 intrinsics
    T_parent_cam: FloatArray  # 4x4, OpenCV optical frame -> parent
    parent: str  # "base" or "gripper_root"


@dataclass(slots=True)
class Observation:
    """The newest ``n_obs_steps`` of every input, oldest first (index -1 is the latest)."""

    t: float
    arm: list[ArmState]
    gripper: list[GripperState]
    perception: list[PerceptionOutput]
    vdf_window: np.ndarray  # (T, N, 4) float32, the perception horizon
    c_window: np.ndarray  # (T,) contact confidence
    cameras: dict[str, CameraView] = field(default_factory=dict)  # latest frame per role


@dataclass(slots=True)
class ActionChunk:
    """``k`` actions due at ``t0 + i * dt``."""

    t0: float
    dt: float
    arm_poses: FloatArray  # (k, 6) absolute TCP targets, base frame
    gripper_deltas: FloatArray  # (k,) metres, + opens, superposed onto the measured width
    gripper_speed: float | None = None  # m/s, None: device maximum (the guard clamps)
    gripper_force: float | None = None  # N
    done: bool = False  # the policy considers the episode finished
    label: str = ""  # phase name, for logs and recordings
    # (k,) absolute gripper width targets (m), for policies trained on absolute gripper actions:
    # when set, the command task sends these widths (through the guard) instead of superposing
    # ``gripper_deltas`` onto the measured opening (keep the deltas at zero then)
    gripper_targets: FloatArray | None = None

    def __post_init__(self) -> None:
        self.arm_poses = np.asarray(self.arm_poses, dtype=np.float64).reshape(-1, 6)
        self.gripper_deltas = np.asarray(self.gripper_deltas, dtype=np.float64).reshape(-1)
        if self.arm_poses.shape[0] != self.gripper_deltas.shape[0]:
            raise ValueError(
                f"action chunk has {self.arm_poses.shape[0]} arm poses "
                f"but {self.gripper_deltas.shape[0]} gripper deltas"
            )
        if self.gripper_targets is not None:
            self.gripper_targets = np.asarray(self.gripper_targets, dtype=np.float64).reshape(-1)
            if self.gripper_targets.shape[0] != self.arm_poses.shape[0]:
                raise ValueError(
                    f"action chunk has {self.arm_poses.shape[0]} arm poses "
                    f"but {self.gripper_targets.shape[0]} gripper targets"
                )
        if not self.dt > 0:
            raise ValueError(f"action chunk dt must be > 0, got {self.dt}")

    def __len__(self) -> int:
        return int(self.arm_poses.shape[0])

    def times(self) -> FloatArray:
        out: FloatArray = self.t0 + self.dt * np.arange(len(self), dtype=np.float64)
        return out

    def drop_before(self, k: int) -> ActionChunk:
        """The same chunk without its first ``k`` actions (``t0`` moves on by ``k * dt``)."""
        if not 0 <= k <= len(self):
            raise ValueError(f"cannot drop {k} actions of a chunk of {len(self)}")
        return ActionChunk(
            t0=self.t0 + k * self.dt,
            dt=self.dt,
            arm_poses=self.arm_poses[k:],
            gripper_deltas=self.gripper_deltas[k:],
            gripper_speed=self.gripper_speed,
            gripper_force=self.gripper_force,
            done=self.done,
            label=self.label,
            gripper_targets=None if self.gripper_targets is None else self.gripper_targets[k:],
        )

    def index_at(self, t: float) -> int | None:
        """The action due at ``t`` (the last one whose time is <= t + dt/2), None if past the end."""
        i = int(np.floor((t - self.t0) / self.dt + 0.5))
        if i < 0:
            return 0
        if i >= len(self):
            return None
        return i


class Policy(Protocol):
    """``predict`` maps an observation window to a timestamped action chunk.

    A policy may also have ``camera_roles``, the camera views ``predict`` reads (a sequence of
    roles); without it every view counts as read. In lockstep the runtime waits for a frame
    before the policy runs only when the policy reads that camera (:func:`policy_camera_roles`).
    """

    name: str
    #: True when predict() is cheap enough to run on the event loop (scripted controllers).
    inline: bool

    def reset(self, seed: int) -> None: ...

    def predict(self, obs: Observation) -> ActionChunk: ...


def policy_camera_roles(policy: object) -> frozenset[str] | None:
    """The camera roles ``policy`` reads, or None when it does not say (then: every one)."""
    roles = getattr(policy, "camera_roles", None)
    return None if roles is None else frozenset(str(r) for r in roles)
