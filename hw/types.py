"""Value types shared by every HAL backend and by the runtime.

Units are SI everywhere: metres, seconds, newtons, radians. Poses follow ur_rtde:
``[x, y, z, rx, ry, rz]`` with a rotation vector (axis * angle) in the arm's base frame.
Timestamps named ``t_host`` are on the runtime's clock (``time.monotonic()`` in real-time mode,
the simulator's virtual time in lockstep); ``t_device`` is the device's own clock.

Frames:
* ``base``: the arm's base frame (the world frame of the simulator); z up.
* ``tcp``: the tool centre point frame reported by the arm.
* ``gripper_root`` (G): origin at the rigid root between the finger bases; +x from the left
  finger towards the right finger (the closing axis), +y along the fingers from root to tips
  (the paper's longitudinal axis), +z = x × y. The VDF is expressed in this frame.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
UInt8Array = npt.NDArray[np.uint8]


class SafetyMode(enum.IntEnum):
    """UR controller safety modes (values as ``RTDEReceiveInterface.getSafetyMode()``)."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13

    @property
    def allows_motion(self) -> bool:
        return self in (SafetyMode.NORMAL, SafetyMode.REDUCED)


class RobotMode(enum.IntEnum):
    """UR robot modes (values as ``RTDEReceiveInterface.getRobotMode()``)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """What ``vista-rt doctor`` prints for a device."""

    kind: str  # "arm" | "gripper" | "camera"
    backend: str
    model: str
    serial: str
    firmware: str = ""
    extra: dict[str, str] = field(default_factory=dict)


class FaultKind(enum.Enum):
    """What a device reports through :meth:`hw.interfaces.Device.subscribe_faults`."""

    PROTECTIVE_STOP = "protective_stop"
    SAFETY_MODE = "safety_mode"  # any safety mode that forbids motion other than a protective stop
    PROGRAM_STOPPED = "program_stopped"  # the control script is not running (robot watchdog, ...)
    DISCONNECTED = "disconnected"
    STALE = "stale"  # the device's own timestamps stopped advancing
    TIMEOUT = "timeout"
    HARDWARE = "hardware"  # a device's hardware-error status
    PROTOCOL = "protocol"  # repeated bad frames


@dataclass(frozen=True, slots=True)
class DeviceFault:
    device: str
    kind: FaultKind
    detail: str
    t_host: float


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole intrinsics of the colour stream (depth is aligned to it)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1.0  # metres per raw depth unit; RGBDFrame.depth is already in metres

    def matrix(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class Extrinsics:
    """Rigid transform ``T_parent_camera`` (4x4): a point in the camera's optical frame
    (x right, y down, z forward, OpenCV convention) maps to ``parent`` by ``T @ p``."""

    parent: str  # "base" for the global camera, "gripper_root" for the wrist camera
    matrix: FloatArray

    @staticmethod
    def identity(parent: str) -> Extrinsics:
        return Extrinsics(parent=parent, matrix=np.eye(4))


@dataclass(slots=True)
class RGBDFrame:
    """One depth-aligned RGB-D frame.

    ``depth`` is float32 metres aligned to the colour image, ``0.0`` where depth is invalid.
    """

    seq: int
    t_host: float
    t_device: float
    color: UInt8Array  # (H, W, 3) RGB
    depth: Float32Array  # (H, W) metres
    serial: str


@dataclass(frozen=True, slots=True)
class ArmLimits:
    """Motion limits of an arm's TCP (UR3 defaults)."""

    max_tcp_speed: float = 1.0  # m/s
    max_tcp_accel: float = 4.0  # m/s^2
    max_tcp_angular_speed: float = 3.0  # rad/s
    max_tcp_angular_accel: float = 10.0  # rad/s^2


@dataclass(slots=True)
class ArmState:
    """Measured arm state, stamped with the controller's clock."""

    t_controller: float
    t_host: float
    tcp_pose: FloatArray  # (6,)
    joints: FloatArray  # (6,)
    tcp_speed: FloatArray  # (6,)
    tcp_force: FloatArray  # (6,) N and N·m at the TCP
    safety_mode: SafetyMode
    robot_mode: RobotMode
    program_running: bool
    connected: bool

    @property
    def protective_stop(self) -> bool:
        return self.safety_mode == SafetyMode.PROTECTIVE_STOP


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A TCP pose the arm should reach at clock time ``t`` (runtime clock)."""

    t: float
    pose: FloatArray  # (6,)


class GripperFault(enum.IntEnum):
    NONE = 0
    TIMEOUT = 1
    OVERLOAD = 2
    OVERHEAT = 3
    ELECTRICAL = 4
    COMMUNICATION = 5
    OTHER = 6


@dataclass(slots=True)
class GripperState:
    t_host: float
    t_device: float
    width: float  # m, measured opening between the finger roots
    speed: float  # m/s, signed (+ opening)
    force: float  # N, estimated grip force (from current / actuator effort)
    moving: bool
    fault: GripperFault = GripperFault.NONE
    fault_detail: str = ""


@dataclass(frozen=True, slots=True)
class GripperCommand:
    """Move the fingers to ``width`` (m) at no more than ``speed`` (m/s) and ``force`` (N)."""

    width: float
    speed: float
    force: float


@dataclass(slots=True)
class EdgeGroundTruth:
    """Simulator ground truth of the fingers' inner (contact) edges, in the gripper-root frame.

    Only tests, metrics and the explicitly named oracle perception may read this.
    ``left``/``right`` are (M, 3) points from finger root to tip; ``left_rest``/``right_rest``
    are the same points of the undeformed fingers at the current opening.
    """

    t_host: float
    width: float
    left: FloatArray
    right: FloatArray
    left_rest: FloatArray
    right_rest: FloatArray
    contact_force_left: FloatArray  # (3,) N in gripper-root frame
    contact_force_right: FloatArray
    in_contact: bool
    object_poses: dict[str, FloatArray] = field(default_factory=dict)  # name -> (7,) pos+quat(wxyz)
