"""Pydantic models of every backend's settings (light: no SDK imports here).

The ``backend`` field is the discriminator that :mod:`hw.registry` uses to pick the class.
Unknown keys are refused (``extra="forbid"``) so a typo never silently falls back to a default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Vec3 = tuple[float, float, float]
Pose6 = tuple[float, float, float, float, float, float]
PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# --------------------------------------------------------------------------- arm


class ArmLimitsConfig(StrictModel):
    """UR3 TCP limits (the controller's defaults for a UR3 with a 0.5 kg payload)."""

    max_tcp_speed: PosFloat = 1.0
    max_tcp_accel: PosFloat = 4.0
    max_tcp_angular_speed: PosFloat = 3.0
    max_tcp_angular_accel: PosFloat = 10.0


class SimArmConfig(StrictModel):
    backend: Literal["sim"] = "sim"
    limits: ArmLimitsConfig = ArmLimitsConfig()
    protective_stop_force: PosFloat = 150.0  # N of TCP contact force that trips a protective stop
    home_pose: Pose6 = (0.0, -0.30, 0.25, 3.14159265, 0.0, 0.0)  # TCP pointing down
    state_latency_s: NonNegFloat = 0.0  # simulated transport delay of the state stream


class UR3ArmConfig(StrictModel):
    backend: Literal["ur3"]
    host: str
    frequency_hz: Annotated[float, Field(ge=-1)] = -1.0  # -1: 125 Hz (CB3) / 500 Hz (e-Series)
    lookahead_time: Annotated[float, Field(ge=0.03, le=0.2)] = 0.1
    gain: Annotated[float, Field(ge=100, le=2000)] = 300.0
    limits: ArmLimitsConfig = ArmLimitsConfig()
    connect_timeout_s: PosFloat = 5.0
    state_stale_s: PosFloat = 0.05  # controller timestamp older than this is a fault
    watchdog_min_frequency_hz: PosFloat = 10.0
    tcp_offset: Pose6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_port: int = 30003


ArmConfig = Annotated[SimArmConfig | UR3ArmConfig, Field(discriminator="backend")]


# --------------------------------------------------------------------------- gripper


class GripperRangeMixin(StrictModel):
    width_min: NonNegFloat = 0.0
    width_max: PosFloat = 0.085
    max_speed: PosFloat = 0.10  # m/s
    max_force: PosFloat = 40.0  # N

    @model_validator(mode="after")
    def _range(self) -> GripperRangeMixin:
        if self.width_min >= self.width_max:
            raise ValueError(f"width_min ({self.width_min}) must be smaller than width_max ({self.width_max})")
        return self


class FinRayFingerConfig(StrictModel):
    """Passive compliant finger: the inner edge is a chain of links on spring hinges."""

    n_links: Annotated[int, Field(ge=6, le=32)] = 8
    length: PosFloat = 0.08  # m, root to tip
    bend_stiffness: PosFloat = 0.6  # N·m/rad per hinge about the finger-plane normal (x-bending)
    twist_stiffness: PosFloat = 1.5  # N·m/rad per hinge out of plane (z-bending)
    damping: PosFloat = 0.02
    friction: PosFloat = 1.2


class SimGripperConfig(GripperRangeMixin):
    backend: Literal["sim"] = "sim"
    finger: FinRayFingerConfig = FinRayFingerConfig()
    command_latency_s: NonNegFloat = 0.0


class DynamixelGripperConfig(GripperRangeMixin):
    backend: Literal["dynamixel"]
    port: str  # /dev/ttyUSB0, or any pyserial URL
    baudrate: int = 57600
    servo_id: Annotated[int, Field(ge=0, le=252)] = 1
    ticks_at_width_min: int = 2048  # calibration: position ticks with the fingers closed
    ticks_at_width_max: int = 1024  # position ticks with the fingers fully open
    current_limit_ma: PosFloat = 600.0
    newton_per_ma: PosFloat = 0.05  # grip force per mA of present current (calibrated)
    timeout_s: PosFloat = 0.05
    retries: Annotated[int, Field(ge=0, le=10)] = 2


class RobotiqGripperConfig(GripperRangeMixin):
    backend: Literal["robotiq"]
    port: str
    baudrate: int = 115200
    slave_id: Annotated[int, Field(ge=1, le=247)] = 9
    model: Literal["2f-85", "2f-140"] = "2f-85"
    timeout_s: PosFloat = 0.05
    retries: Annotated[int, Field(ge=0, le=10)] = 2


GripperConfig = Annotated[
    SimGripperConfig | DynamixelGripperConfig | RobotiqGripperConfig, Field(discriminator="backend")
]


# --------------------------------------------------------------------------- cameras


class CameraStreamMixin(StrictModel):
    width: Annotated[int, Field(ge=16, le=4096)] = 320
    height: Annotated[int, Field(ge=16, le=4096)] = 240
    fps: PosFloat = 20.0
    serial: str = ""


class SimCameraConfig(CameraStreamMixin):
    backend: Literal["sim"] = "sim"
    fovy_deg: Annotated[float, Field(gt=1, lt=170)] = 58.0
    depth_noise_std: NonNegFloat = 0.0  # m, Gaussian, grows with depth^2 as on RealSense
    depth_hole_fraction: Probability = 0.0
    drop_probability: Probability = 0.0
    near: PosFloat = 0.02
    far: PosFloat = 3.0


class RealSenseCameraConfig(CameraStreamMixin):
    backend: Literal["realsense"]
    serial: str = ""  # required unless playback is set
    fps: PosFloat = 30.0  # a rate the camera offers (6, 15, 30, 60, 90); the runtime samples the newest frame
    # depth stream size; None: the colour width/height. Depth is aligned to colour either way. The L515
    # has no common size (depth 1024x768/640x480/320x240, colour 1920x1080/1280x720/960x540).
    depth_width: Annotated[int, Field(ge=16, le=4096)] | None = None
    depth_height: Annotated[int, Field(ge=16, le=4096)] | None = None
    playback: Path | None = None
    playback_real_time: bool = True  # play a recording at its recorded rate (False: as fast as read)
    auto_exposure_priority: bool = False
    # T_parent_camera of the colour optical frame: YAML/JSON {parent: base|gripper_root, matrix: 4x4}.
    # None: identity (with a warning) in "base" for the global camera, "gripper_root" for the wrist camera.
    extrinsics_file: Path | None = None
    timeout_s: PosFloat = 1.0
    start_timeout_s: PosFloat = 20.0

    @model_validator(mode="after")
    def _serial_or_playback(self) -> RealSenseCameraConfig:
        if not self.serial and self.playback is None:
            raise ValueError("a realsense camera needs 'serial' or 'playback'")
        if self.fps != int(self.fps):
            raise ValueError(f"a realsense fps must be a whole number the camera offers (e.g. 15, 30), got {self.fps}")
        if (self.depth_width is None) != (self.depth_height is None):
            raise ValueError("set both depth_width and depth_height, or neither")
        return self


CameraConfig = Annotated[SimCameraConfig | RealSenseCameraConfig, Field(discriminator="backend")]


class SimTactileConfig(CameraStreamMixin):
    """Simulated visuo-tactile pad (GelSight / DM-Tac-like) on the fingers' inner faces
    (:mod:`hw.sim.tactile`): a camera of role "tactile" whose image is the gel, lit by the
    indentation that the finger contacts press into it. Rows run along the finger (root to
    tip), columns across it; ``fingers: both`` puts the left pad in the left half of the image
    and the right pad in the right half."""

    backend: Literal["sim"] = "sim"
    width: Annotated[int, Field(ge=16, le=1024)] = 64
    height: Annotated[int, Field(ge=16, le=1024)] = 64
    fingers: Literal["left", "right", "both"] = "both"
    pad_start: NonNegFloat = 0.0  # m from the finger root along the finger where the pad begins
    pad_length: PosFloat | None = None  # m of finger the pad covers; None: from pad_start to the tip
    stiffness: PosFloat = 2500.0  # N/m: a point load of F newtons indents the gel by F / stiffness
    footprint_sigma: PosFloat = 0.002  # m, Gaussian spread of a contact in the gel
    max_indentation: PosFloat = 0.002  # m, the gel saturates smoothly toward this depth
    read_noise: bool = True  # +-1 LSB colour noise like the sim RGB cameras (seeded; frozen-stream checks need it)
    noise_std: NonNegFloat = 0.0  # extra Gaussian colour noise (8-bit levels, seeded)
    drop_probability: Probability = 0.0

    @model_validator(mode="after")
    def _even_split(self) -> SimTactileConfig:
        if self.fingers == "both" and self.width % 2:
            raise ValueError(f"fingers 'both' splits the image in two halves: width must be even, got {self.width}")
        return self


class CamerasConfig(StrictModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    global_: CameraConfig = Field(default_factory=SimCameraConfig, alias="global")
    wrist: CameraConfig | None = Field(default_factory=lambda: SimCameraConfig(width=424, height=240))
    tactile: SimTactileConfig | None = None  # None: no tactile pad (the tdf-dm baseline needs one)


# --------------------------------------------------------------------------- simulator


class SimObjectConfig(StrictModel):
    shape: Literal["box", "cylinder"] = "box"
    width: PosFloat = 0.04  # m across the grasp
    height: PosFloat = 0.06
    mass: PosFloat = 0.05
    friction: PosFloat = 0.9
    position: tuple[float, float] = (0.0, -0.30)  # x, y on the table (base frame)
    position_noise: NonNegFloat = 0.0  # m, uniform, seeded


SimFaultKind = Literal[
    "camera_stop",
    "camera_freeze",
    "arm_disconnect",
    "arm_protective_stop",
    "gripper_timeout",
    "device_hang",
    "physics_blowup",
]


class SimFaultConfig(StrictModel):
    kind: SimFaultKind
    target: str = ""  # camera role for camera faults; ignored otherwise
    at_s: NonNegFloat = 1.0  # sim time after episode start


class SimWorldConfig(StrictModel):
    timestep: Annotated[float, Field(gt=0, le=0.01)] = 0.002
    table_height: float = 0.0
    object: SimObjectConfig = SimObjectConfig()
    faults: tuple[SimFaultConfig, ...] = ()
    realtime_factor: PosFloat = 1.0  # real-time mode only: sim seconds per wall second
    # where the sim cameras draw: "process" (a child process per camera, off this process's
    # GIL) or "thread" (the world's one GL thread in this process)
    renderer: Literal["process", "thread"] = "process"


class HalConfig(StrictModel):
    arm: ArmConfig = Field(default_factory=SimArmConfig)
    gripper: GripperConfig = Field(default_factory=SimGripperConfig)
    cameras: CamerasConfig = CamerasConfig()
    sim: SimWorldConfig = SimWorldConfig()

    def backends(self) -> dict[str, str]:
        out: dict[str, str] = {
            "arm": self.arm.backend,
            "gripper": self.gripper.backend,
            "cameras.global": self.cameras.global_.backend,
        }
        if self.cameras.wrist is not None:
            out["cameras.wrist"] = self.cameras.wrist.backend
        if self.cameras.tactile is not None:
            out["cameras.tactile"] = self.cameras.tactile.backend
        return out

    @property
    def is_sim(self) -> bool:
        return all(b == "sim" for b in self.backends().values())

    @model_validator(mode="after")
    def _all_or_none_sim(self) -> HalConfig:
        backends = self.backends()
        sim = sorted(k for k, b in backends.items() if b == "sim")
        if sim and len(sim) != len(backends):
            real = sorted(k for k, b in backends.items() if b != "sim")
            raise ValueError(
                f"sim devices ({', '.join(sim)}) share one simulated world and cannot be mixed "
                f"with real devices ({', '.join(real)}): set every backend to sim, or none"
            )
        return self
