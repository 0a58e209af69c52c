"""The service configuration: one pydantic model tree, validated strictly.

``config.yaml`` at the repository root is the default. Every section refuses unknown keys, and
cross-field rules (latency budgets shorter than the tick period, a workspace box with
min <= max, lockstep only on the simulator) are checked here so that a bad file fails before
anything moves. :mod:`vista_rt.configio` loads files, applies ``--set`` overrides and turns
validation errors into one line each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from hw.config import HalConfig, NonNegFloat, PosFloat, Probability, StrictModel, Vec3


class WorkspaceConfig(StrictModel):
    """Axis-aligned box (base frame, metres) that every TCP target must stay inside."""

    min: Vec3 = (-0.30, -0.55, 0.005)
    max: Vec3 = (0.30, -0.10, 0.45)

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceConfig:
        for axis, lo, hi in zip("xyz", self.min, self.max, strict=True):
            if lo > hi:
                raise ValueError(f"workspace min.{axis} ({lo}) is greater than max.{axis} ({hi})")
        return self


class SafetyConfig(StrictModel):
    workspace: WorkspaceConfig = WorkspaceConfig()
    max_tcp_speed: PosFloat = 0.25  # m/s, tighter than the arm's own limit
    max_tcp_accel: PosFloat = 1.5  # m/s^2
    max_tcp_angular_speed: PosFloat = 1.0  # rad/s
    max_gripper_increment: PosFloat = 0.004  # m per command
    max_gripper_force: PosFloat = 30.0  # N
    max_deformation_energy: PosFloat = 0.012  # m (E_spatial); closing further beyond this is refused


class BudgetsConfig(StrictModel):
    """Per-stage latency budgets in seconds (each must fit in one tick)."""

    camera: PosFloat = 0.040  # capture latency: exposure (or render) timestamp -> frame in its ring
    perception: PosFloat = 0.015
    policy: PosFloat = 0.045
    command: PosFloat = 0.010  # guard + sending to the arm and gripper


class PhasesConfig(StrictModel):
    """Offsets (s) of the tasks inside each tick; state and cameras run at offset 0."""

    perception: NonNegFloat = 0.016
    policy: NonNegFloat = 0.030  # the watchdog runs at the same offset, just before the policy
    command: NonNegFloat = 0.032

    @model_validator(mode="after")
    def _ordered(self) -> PhasesConfig:
        if not self.perception <= self.policy <= self.command:
            raise ValueError(
                f"phases must be ordered perception <= policy <= command, got "
                f"{self.perception}, {self.policy}, {self.command}"
            )
        return self


class StalenessConfig(StrictModel):
    """Maximum age (s) of each input before it counts as stale."""

    camera: PosFloat = 0.15
    arm_state: PosFloat = 0.10  # two ticks: read once per tick (ur3 flags a stale controller clock itself)
    gripper_state: PosFloat = 0.15
    perception: PosFloat = 0.15


class WatchdogConfig(StrictModel):
    """Escalation: hold (repeat the last safe target) -> stop (servo stop, latched) ->
    protective stop (latched, operator must clear)."""

    overruns_before_stop: Annotated[int, Field(ge=1)] = 3  # consecutive budget overruns
    rejects_before_stop: Annotated[int, Field(ge=1)] = 3  # consecutive guard rejections (NaN, ...)
    stale_factor_stop: Annotated[float, Field(ge=1)] = 2.0  # stale for this many times the limit -> stop
    device_timeout_s: PosFloat = 0.25  # bound on any single device call
    arm_watchdog_hz: PosFloat = 10.0  # robot-side watchdog frequency (setWatchdog)
    # Latency budgets are a real-time property. In lockstep, compute time does not move the
    # virtual clock, so by default overruns are counted but do not escalate there.
    enforce_budgets: Literal["always", "realtime", "never"] = "realtime"


class RuntimeConfig(StrictModel):
    rate_hz: Annotated[float, Field(gt=0, le=200)] = 20.0
    time_mode: Literal["lockstep", "realtime"] = "lockstep"
    budgets: BudgetsConfig = BudgetsConfig()
    phases: PhasesConfig = PhasesConfig()
    staleness: StalenessConfig = StalenessConfig()
    watchdog: WatchdogConfig = WatchdogConfig()
    ring_capacity: Annotated[int, Field(ge=4, le=4096)] = 64
    # per-device latencies measured by tools/calibrate_latency.py: capture and state times are
    # corrected by them, commands are sent early by them (none: all 0)
    latency_file: Path | None = None

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @model_validator(mode="after")
    def _budgets_fit_tick(self) -> RuntimeConfig:
        period = self.period
        for stage, budget in self.budgets.model_dump().items():
            if budget >= period:
                raise ValueError(
                    f"budgets.{stage} = {budget} s is not shorter than the tick period {period:.4f} s "
                    f"(rate_hz = {self.rate_hz})"
                )
        if self.phases.command >= period:
            raise ValueError(f"phases.command = {self.phases.command} s is not inside the tick period {period:.4f} s")
        return self


class EnergyConfig(StrictModel):
    """Energy Aggregation Denoising (paper Eq. 3-5)."""

    # Defaults for the simulated wrist camera (tools/eval_perception.py, tuned on seeds outside
    # the held-out set): its free-finger VDF stays under ~0.1 mm, and contact shows as
    # 0.2-0.5 mm of energy one or two frames after first touch. A real camera's noise floor
    # comes from `vista-rt calibrate-noise-floor` (perception.calibration_file).
    tau_noise: NonNegFloat = 0.00005  # m, per-point noise floor
    e_mid: NonNegFloat = 0.0002  # m, sigmoid centre
    k: PosFloat = 25000.0  # 1/m, sigmoid gain (c_raw(0) = 0.7 %)
    alpha: Annotated[float, Field(gt=0, le=1)] = 0.8  # EMA factor


class PerceptionConfig(StrictModel):
    mode: Literal["auto", "oracle", "vision"] = "auto"  # auto: vision when a wrist camera exists
    n_points: Annotated[int, Field(ge=4, le=256)] = 16
    horizon: Annotated[int, Field(ge=1, le=64)] = 4  # T frames of VDF given to the policy
    energy: EnergyConfig = EnergyConfig()
    calibration_file: Path | None = None  # noise-floor calibration written by calibrate-noise-floor


class PolicyConfig(StrictModel):
    # "auto": the task's shipped VISTA checkpoint when there is one, else the expert; "expert":
    # the task's scripted expert; "scripted-grasp"; or a learned variant name (vista, dp3, ...)
    name: str = "auto"
    checkpoint: Path | None = None  # learned variants: checkpoint path; None: the task's shipped one
    threads: Annotated[int, Field(ge=1, le=64)] = 2  # torch threads for learned-policy inference
    # learned policies: the UNet's denoising step through torch.compile (Inductor, needs a C++
    # compiler); compiled and warmed up when the policy loads (about a minute the first time,
    # seconds from Inductor's on-disk cache after that)
    compile: bool = False
    # learned policies: DDIM steps per chunk; None: the checkpoint's (its model config's)
    inference_steps: Annotated[int, Field(ge=1, le=1000)] | None = None
    # start the next inference when the current chunk has at most this many actions left;
    # None: automatic, ceil(inference p99 / period) + 1 (lockstep: lockstep_latency_s instead of p99)
    replan_lead: Annotated[int, Field(ge=1, le=64)] | None = None
    # lockstep only: virtual time an inference takes (the clock holds while it computes, then the
    # chunk is delivered this long after its observation); 0: delivered at the observation's time
    lockstep_latency_s: NonNegFloat = 0.0
    n_obs_steps: Annotated[int, Field(ge=1, le=16)] = 2
    n_action_steps: Annotated[int, Field(ge=1, le=64)] = 8
    close_increment: PosFloat = 0.002  # m per tick (scripted controller)
    contact_threshold: Probability = 0.5  # c_t above which the scripted controller squeezes, then lifts
    grip_energy: PosFloat = 0.003  # m, E_spatial the scripted controller squeezes to before lifting
    tcp_to_fingertip: PosFloat | None = None  # m along the tool axis; None: from the simulator's geometry


class RecorderConfig(StrictModel):
    enabled: bool = True
    out_dir: Path = Path("runs")
    # camera streams to record (roles not configured in hal.cameras are skipped)
    cameras: tuple[Literal["global", "wrist", "tactile"], ...] = ("global", "wrist", "tactile")
    image_every: Annotated[int, Field(ge=1)] = 1  # record every k-th camera frame
    flush_interval_s: Annotated[float, Field(gt=0, le=1.0)] = 0.5


class LoggingConfig(StrictModel):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["console", "json"] = "console"


class TaskConfig(StrictModel):
    name: Literal["grasping", "cap-unscrewing", "calligraphy"] = "grasping"
    time_limit_s: PosFloat | None = None  # s; None: the task's own limit
    lift_height: PosFloat = 0.08  # m above the grasp height that counts as lifted
    # Variants each episode draws from (seeded): task-specific names, or "seen" / "unseen"
    # (the paper's training and held-out sets). Empty: the task's default set.
    variants: tuple[str, ...] = ()
    disturbance: str | None = None  # a task- or camera-level disturbance name (see README)
    # Task-specific settings, validated by the task's own model (tasks are plug-ins; each one
    # documents its keys, and unknown keys are refused there with the same one-line errors).
    options: dict[str, Any] = Field(default_factory=dict)


class Config(StrictModel):
    hal: HalConfig = HalConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    safety: SafetyConfig = SafetyConfig()
    perception: PerceptionConfig = PerceptionConfig()
    policy: PolicyConfig = PolicyConfig()
    task: TaskConfig = TaskConfig()
    recorder: RecorderConfig = RecorderConfig()
    logging: LoggingConfig = LoggingConfig()
    seed: Annotated[int, Field(ge=0)] = 0
    episodes: Annotated[int, Field(ge=1)] = 1

    @model_validator(mode="after")
    def _cross_checks(self) -> Config:
        if self.runtime.time_mode == "lockstep" and not self.hal.is_sim:
            raise ValueError("runtime.time_mode 'lockstep' needs the simulated HAL; real devices run in 'realtime'")
        if self.safety.max_tcp_speed > self.hal.arm.limits.max_tcp_speed:
            raise ValueError(
                f"safety.max_tcp_speed ({self.safety.max_tcp_speed}) exceeds the arm's limit "
                f"hal.arm.limits.max_tcp_speed ({self.hal.arm.limits.max_tcp_speed})"
            )
        if self.perception.mode == "oracle" and not self.hal.is_sim:
            raise ValueError("perception.mode 'oracle' reads simulator ground truth and is refused on real hardware")
        return self
