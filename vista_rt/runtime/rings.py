"""The ring buffers one episode's tasks share, with their record layouts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hw.interfaces import Camera
from hw.ring import RingBuffer

ARM_FIELDS = {
    "tcp_pose": ((6,), np.float64),
    "joints": ((6,), np.float64),
    "tcp_speed": ((6,), np.float64),
    "tcp_force": ((6,), np.float64),
    "t_controller": ((), np.float64),
    "safety_mode": ((), np.int32),
    "program_running": ((), np.bool_),
    "connected": ((), np.bool_),
}
GRIPPER_FIELDS = {
    "width": ((), np.float64),
    "speed": ((), np.float64),
    "force": ((), np.float64),
    "moving": ((), np.bool_),
    "fault": ((), np.int32),
}
ACTION_FIELDS = {
    "tcp_target": ((6,), np.float64),  # first approved waypoint sent this tick
    "gripper_delta": ((), np.float64),  # increment asked for by the policy
    "gripper_target": ((), np.float64),  # absolute width sent (NaN: none sent)
    "sent_arm": ((), np.bool_),
    "sent_gripper": ((), np.bool_),
    "level": ((), np.int32),  # watchdog level when the command was made
    "obs_t": ((), np.float64),  # observation time the chunk was computed from
    "capture_t": ((), np.float64),  # capture time of the newest frame behind that observation
}


def perception_fields(n_points: int) -> dict[str, tuple[tuple[int, ...], type]]:
    return {
        "vdf": ((n_points, 4), np.float32),
        "energy": ((), np.float64),
        "c_raw": ((), np.float64),
        "c_t": ((), np.float64),
        "status": ((), np.int32),
        "valid": ((), np.bool_),
        "frame_t": ((), np.float64),
    }


def camera_fields(cam: Camera) -> dict[str, tuple[tuple[int, ...], type]]:
    k = cam.intrinsics
    return {
        "color": ((k.height, k.width, 3), np.uint8),
        "depth": ((k.height, k.width), np.float32),
        "seq": ((), np.int64),
        "t_device": ((), np.float64),
    }


@dataclass
class Rings:
    arm: RingBuffer
    gripper: RingBuffer
    perception: RingBuffer
    action: RingBuffer
    cameras: dict[str, RingBuffer]

    @classmethod
    def create(cls, cameras: dict[str, Camera], n_points: int, capacity: int) -> Rings:
        return cls(
            arm=RingBuffer(ARM_FIELDS, capacity),
            gripper=RingBuffer(GRIPPER_FIELDS, capacity),
            perception=RingBuffer(perception_fields(n_points), capacity),
            action=RingBuffer(ACTION_FIELDS, capacity),
            cameras={role: RingBuffer(camera_fields(cam), 8) for role, cam in cameras.items()},
        )

    def all(self) -> dict[str, RingBuffer]:
        out = {"arm": self.arm, "gripper": self.gripper, "perception": self.perception, "action": self.action}
        out.update({f"camera/{role}": r for role, r in self.cameras.items()})
        return out
