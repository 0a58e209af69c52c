"""Measure camera, arm and gripper latencies, commanded against measured, and write the latency
calibration file the runtime uses to time-align observations and actions.

    .venv/bin/python tools/calibrate_latency.py [--config FILE] [--set KEY=VALUE ...]
        [--out latency.yaml] [--trials 5] [--skip arm|gripper|cameras] [--yes]
    .venv/bin/python tools/calibrate_latency.py --show latency.yaml

It opens the configured HAL (simulated, emulated or real) and, with every command approved by
the safety guard:

* **arm** (``arm_command``): ramps the TCP ``--arm-travel`` along base x at ``--arm-speed``,
  away and back on alternate trials. The waypoints ask for motion from time ``t_a``; a line
  fitted to the measured ramp (20-80 % of its travel, on true measurement times) meets the
  rest level at the onset; the latency is ``onset - t_a`` (what the runtime must lead
  waypoints by).
* **gripper** (``gripper_command``): moves by one guard increment at ``--gripper-speed``, closing
  and opening in turn; latency = width-ramp onset - the time ``move()`` was called.
* **state offsets** (``arm_state``, ``gripper_state``): ``t_host`` of each state against the
  device's own timestamp mapped to the host clock: exactly for the simulator (its clock is the
  runtime's), through the lower envelope of ``t_host - t_device`` for a device with its own clock
  (the minimum transport delay is then not observable and counts as 0), 0 for a device without
  a clock (Robotiq).
* **cameras** (``camera.<role>``): the wrist camera watches the fingers during the gripper
  trials and the global camera watches the arm during the arm trials; the onset of image motion
  (sub-pixel Lucas-Kanade displacement per image tile, summed over frames, same line fit) minus
  the true motion onset is the capture offset. Where no motion is seen (a recording, a software
  device), the offset comes from the frame timestamps: a RealSense stamping on a host clock
  (global time) gives ``t_host - t_device`` directly; a hardware clock leaves only the jitter.

A table (applied value, p50, p99, spread per entry) is printed and the file written. Exit codes:
0 written; 1 written, but some entry could not be measured; 2 usage, configuration or file
error; 3 hardware error; 4 the safety guard refused a calibration motion.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import structlog

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hw.errors import (  # noqa: E402
    HalConfigError,
    HalConnectionError,
    HalError,
    HalTimeoutError,
    ProtectiveStopError,
)
from hw.interfaces import Camera, Hal  # noqa: E402
from hw.types import DeviceFault, RGBDFrame, Waypoint  # noqa: E402
from vista_rt.argtypes import positive_float, positive_int  # noqa: E402
from vista_rt.config import Config  # noqa: E402
from vista_rt.configio import ConfigError, load_config, resolve_config_path  # noqa: E402
from vista_rt.console import Console  # noqa: E402
from vista_rt.latency import (  # noqa: E402
    Estimate,
    LatencyCalibration,
    LatencyError,
    envelope_offset,
    fit_ramp,
    load_latency,
    save_latency,
    table_rows,
)
from vista_rt.runtime.clock import Clock  # noqa: E402
from vista_rt.safety.guard import SafetyGuard  # noqa: E402

log = structlog.get_logger("tools.calibrate_latency")
PROG = "calibrate_latency"
T = TypeVar("T")

EXIT_OK, EXIT_INCOMPLETE, EXIT_USAGE, EXIT_HAL, EXIT_SAFETY = 0, 1, 2, 3, 4
SKIPPABLE = ("arm", "gripper", "cameras")
WAYPOINT_DT = 0.02  # s between ramp waypoints
TRACK_WIDTH = 320  # px: wider images are reduced (by a whole stride) to at most this width
TRACK_SIGMA = 1.5  # px: smoothing that keeps frame-to-frame motion in the linear range
GRADIENT_FLOOR = 1.0  # grey levels per pixel: weaker gradients carry no usable motion
MIN_TILE_MOTION_PX = 0.3  # a tile that moved less took no part in the motion
MIN_IMAGE_MOTION_PX = 1.0  # summed tile motion below this is "no visible motion"
MIN_VISUAL_TRIALS = 2
MAX_FAILED_IN_A_ROW = 2  # trials refused by a transient fault (stall, timeout) before giving up


class CalibrationError(Exception):
    """A calibration step that cannot go on; ``exit_code`` says which kind."""

    def __init__(self, message: str, exit_code: int = EXIT_HAL) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True, slots=True)
class Options:
    trials: int = 5
    arm_travel: float = 0.016  # m
    arm_speed: float = 0.04  # m/s
    gripper_speed: float = 0.01  # m/s
    lead_s: float = 0.25  # rest before each commanded motion (reference frames, rest level)
    settle_s: float = 0.3  # recording after the commanded motion ended
    warmup_s: float = 0.5  # state and frame timestamps before the first trial
    skip: frozenset[str] = frozenset()


# --------------------------------------------------------------------------- image motion


class MotionTracker:
    """Image motion of one trial: per tile, the summed frame-to-frame Lucas-Kanade displacement.

    A small displacement d of an image I changes it by about ``-d . grad I``; solving that in
    the least-squares sense per tile gives a sub-pixel displacement that is linear in the true
    one while the motion between frames stays below the smoothing scale (the image is reduced
    to at most ``TRACK_WIDTH`` pixels for that). Summed over frames it follows the whole motion,
    whatever the texture, and each tile may move its own way (the two fingers close toward
    each other).
    """

    def __init__(self, tiles: tuple[int, int] = (4, 6)) -> None:
        self.tiles = tiles
        self.prev: np.ndarray[Any, np.dtype[np.float32]] | None = None
        self.cum = np.zeros((tiles[0] * tiles[1], 2))

    @staticmethod
    def prepare(frame: RGBDFrame) -> np.ndarray[Any, np.dtype[np.float32]]:
        import cv2

        w = frame.color.shape[1]
        stride = max(1, math.ceil(w / TRACK_WIDTH))
        img = frame.color[::stride, ::stride].astype(np.float32).mean(axis=2)
        out: np.ndarray[Any, np.dtype[np.float32]] = cv2.GaussianBlur(img, (0, 0), TRACK_SIGMA)
        return out

    def update(self, frame: RGBDFrame) -> np.ndarray[Any, np.dtype[np.float64]]:
        """Feed the next frame; returns the cumulative displacement per tile (tiles x 2, pixels)."""
        img = self.prepare(frame)
        prev, self.prev = self.prev, img
        if prev is None or prev.shape != img.shape:
            return self.cum.copy()
        gy, gx = np.gradient(prev)
        diff = img - prev
        rows, cols = self.tiles
        h, w = img.shape
        k = 0
        for r in range(rows):
            for c in range(cols):
                sl = (slice(r * h // rows, (r + 1) * h // rows), slice(c * w // cols, (c + 1) * w // cols))
                ax, ay, dd = gx[sl].ravel(), gy[sl].ravel(), diff[sl].ravel()
                # without the tile means the fit also absorbs a brightness offset (exposure is not motion)
                ax, ay, dd = ax - ax.mean(), ay - ay.mean(), dd - dd.mean()
                a = np.array([[ax @ ax, ax @ ay], [ax @ ay, ay @ ay]], dtype=np.float64)
                b = -np.array([ax @ dd, ay @ dd], dtype=np.float64)
                # damp tiles without texture: their "motion" would be noise over a tiny gradient
                lam = max(1e-3 * float(np.trace(a)), ax.size * GRADIENT_FLOOR**2)
                self.cum[k] += np.linalg.solve(a + lam * np.eye(2), b)
                k += 1
        return self.cum.copy()


def motion_signal(cum: np.ndarray[Any, np.dtype[np.float64]]) -> np.ndarray[Any, np.dtype[np.float64]]:
    """One number per frame from per-tile cumulative displacements (frames x tiles x 2): each
    moving tile's displacement along the direction it ended up moving, summed (pixels)."""
    final = cum[-1]
    norm = np.linalg.norm(final, axis=1)
    moving = norm > MIN_TILE_MOTION_PX
    if not moving.any():
        return np.zeros(cum.shape[0])
    unit = final[moving] / norm[moving, None]
    out: np.ndarray[Any, np.dtype[np.float64]] = np.einsum("ftc,tc->f", cum[:, moving, :], unit)
    return out


# --------------------------------------------------------------------------- recording


@dataclass(slots=True)
class FrameSample:
    t_host: float
    t_device: float
    trial: int  # -1: outside any trial watched by this camera
    motion: np.ndarray[Any, np.dtype[np.float64]] | None  # per-tile cumulative image motion in the trial


@dataclass(slots=True)
class Recording:
    arm: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # t_host, t_ctrl, xyz
    gripper: list[tuple[float, float, float]] = field(default_factory=list)  # t_host, t_device, width
    frames: dict[str, list[FrameSample]] = field(default_factory=dict)
    camera_errors: dict[str, str] = field(default_factory=dict)


@dataclass(slots=True)
class Watch:
    """Which trial a camera is watching, and the image motion tracked since it started."""

    trial: int = -1
    tracker: MotionTracker = field(default_factory=MotionTracker)


@dataclass(frozen=True, slots=True)
class Trial:
    index: int
    t_start: float
    t_command: float  # arm: the waypoint time motion should start; gripper: when move() was called
    t_end: float
    axis: np.ndarray[Any, np.dtype[np.float64]]  # arm: unit displacement direction
    origin: np.ndarray[Any, np.dtype[np.float64]]  # arm: start position
    excursion: float  # metres the device was told to travel


class Calibrator:
    """Runs the trials on an open HAL and turns the recording into a :class:`LatencyCalibration`."""

    def __init__(self, cfg: Config, hal: Hal, clock: Clock, opts: Options, source: str = "") -> None:
        self.cfg = cfg
        self.source = source
        self.hal = hal
        self.clock = clock
        self.opts = opts
        g = hal.gripper
        self.guard = SafetyGuard(cfg.safety, hal.arm.limits, g.width_range, g.max_speed, g.max_force)
        self.rec = Recording(frames={role: [] for role in hal.cameras})
        self.watch: dict[str, Watch] = {role: Watch() for role in hal.cameras}
        self.world = hal.extras.get("sim_world")
        self.timeout = cfg.runtime.watchdog.device_timeout_s
        # the simulator's controller runs at 125 Hz; a UR3 e-Series publishes at 500 Hz
        self.sample_dt = 0.004 if self.world is not None else 0.002
        self.arm_trials: list[Trial] = []
        self.gripper_trials: list[Trial] = []
        self.notes: list[str] = []
        self.domains: dict[str, str] = {}  # camera role -> timestamp domain its driver reports
        self.missed: dict[str, int] = {}  # stream -> reads that timed out
        self.faults: list[tuple[float, DeviceFault]] = []  # (runtime-clock time, fault) as devices push them
        for dev in hal.devices():
            dev.subscribe_faults(self._on_fault)
        self._done = False

    def _on_fault(self, fault: DeviceFault) -> None:
        self.faults.append((self.clock.now(), fault))

    def _faults_during(self, device: str, t0: float, t1: float) -> list[DeviceFault]:
        return [f for t, f in self.faults if f.device == device and t0 <= t <= t1]

    # ------------------------------------------------------------------ device calls
    async def _call(self, what: str, coro: Awaitable[T]) -> T:
        """A device call bounded by the device timeout (plus a margin for the backend's own)."""
        limit = self.timeout + 1.0
        try:
            async with asyncio.timeout(limit):
                return await coro
        except TimeoutError as exc:
            if isinstance(exc, HalError):
                raise
            raise HalTimeoutError(f"{what}: no answer within {limit:.2f} s") from None

    async def _sample(self, stream: str, what: str, coro: Awaitable[T]) -> T | None:
        """A sampler's read: a timeout (a loaded machine, a slow bus) costs one sample, not the run."""
        try:
            return await self._call(what, coro)
        except HalTimeoutError:
            self.missed[stream] = self.missed.get(stream, 0) + 1
            return None

    # ------------------------------------------------------------------ samplers (one task each)
    async def _sample_arm(self) -> None:
        arm, last_t, last_kick = self.hal.arm, math.nan, -math.inf
        with self.clock.participant("arm-sampler"):
            t_next = self.clock.now()
            while not self._done:
                s = await self._sample("arm", "arm read_state", arm.read_state())
                if s is not None and s.t_host != last_t:
                    last_t = s.t_host
                    p = s.tcp_pose
                    self.rec.arm.append((s.t_host, s.t_controller, float(p[0]), float(p[1]), float(p[2])))
                now = self.clock.now()
                if now - last_kick >= 0.05:  # the robot-side watchdog stops a UR3 that is not kicked
                    await self._sample("arm", "arm kick_watchdog", arm.kick_watchdog())
                    last_kick = now
                t_next = max(t_next + self.sample_dt, now)
                await self.clock.sleep_until(t_next)

    async def _sample_gripper(self) -> None:
        gripper, last_t = self.hal.gripper, math.nan
        with self.clock.participant("gripper-sampler"):
            t_next = self.clock.now()
            while not self._done:
                s = await self._sample("gripper", "gripper read_state", gripper.read_state())
                if s is not None and s.t_host != last_t:
                    last_t = s.t_host
                    self.rec.gripper.append((s.t_host, s.t_device, s.width))
                t_next = max(t_next + self.sample_dt, self.clock.now())
                await self.clock.sleep_until(t_next)

    async def _read_camera(self, role: str, cam: Camera) -> None:
        poll = 0.005
        with self.clock.participant(f"camera-{role}"):
            while not self._done:
                try:
                    frame = await cam.read(timeout=1.0)
                except HalTimeoutError:
                    if self.clock.lockstep:  # nothing due yet: let virtual time move on
                        await self.clock.sleep_until(self.clock.now() + poll)
                    continue
                except HalError as exc:
                    self.rec.camera_errors[role] = str(exc)
                    log.warning("camera stopped delivering", camera=role, error=str(exc))
                    return
                self._on_frame(role, frame)
                if self.clock.lockstep:
                    await self.clock.sleep_until(self.clock.now() + poll)

    def _on_frame(self, role: str, frame: RGBDFrame) -> None:
        w = self.watch[role]
        motion = w.tracker.update(frame) if w.trial >= 0 else None
        self.rec.frames[role].append(FrameSample(frame.t_host, frame.t_device, w.trial, motion))

    def _watch(self, role: str, trial: int) -> None:
        if role in self.watch:
            self.watch[role] = Watch(trial=trial)

    # ------------------------------------------------------------------ trials (the controller)
    async def _arm_trial(self, i: int) -> Trial:
        arm, o = self.hal.arm, self.opts
        s0 = await self._call("arm read_state", arm.read_state())
        origin = np.asarray(s0.tcp_pose, dtype=np.float64).copy()
        axis = np.array([1.0 if i % 2 == 0 else -1.0, 0.0, 0.0])
        self._watch("global", i)
        now = self.clock.now()
        t_a = now + o.lead_s
        ramp_s = o.arm_travel / o.arm_speed
        n = max(1, math.ceil(ramp_s / WAYPOINT_DT - 1e-9))
        wps = [Waypoint(t_a, origin.copy())]
        for k in range(1, n + 1):
            pose = origin.copy()
            pose[:3] += axis * o.arm_speed * min(k * WAYPOINT_DT, ramp_s)
            wps.append(Waypoint(t_a + k * WAYPOINT_DT, pose))
        # brake in two steps (v/2, then rest) so that the guard's acceleration limit holds
        last = wps[-1].pose.copy()
        last[:3] += axis * o.arm_speed * WAYPOINT_DT / 2
        t_last = wps[-1].t
        wps += [Waypoint(t_last + WAYPOINT_DT, last), Waypoint(t_last + 2 * WAYPOINT_DT, last.copy())]
        verdict = self.guard.approve_arm(wps, s0, now)
        if verdict.approved is None:
            raise CalibrationError(f"the safety guard refused the arm ramp: {verdict.reject}", EXIT_SAFETY)
        if verdict.clamps:
            log.warning("arm ramp clamped by the safety guard", clamps=list(verdict.clamps))
        await self._call("arm servo", arm.servo(verdict.approved))
        t_end = t_last + 2 * WAYPOINT_DT + o.settle_s
        await self.clock.sleep_until(t_end)
        self._watch("global", -1)
        return Trial(i, now, t_a, t_end, axis, origin[:3].copy(), o.arm_travel)

    async def _gripper_trial(self, i: int) -> Trial:
        g, o = self.hal.gripper, self.opts
        lo, hi = g.width_range
        step = self.cfg.safety.max_gripper_increment
        s0 = await self._call("gripper read_state", g.read_state())
        close = i % 2 == 0
        if s0.width + step > hi - 1e-4:
            close = True
        elif s0.width - step < lo + 1e-4:
            close = False
        target = s0.width - step if close else s0.width + step
        self._watch("wrist", i)
        t_start = self.clock.now()
        await self.clock.sleep_until(t_start + o.lead_s)
        s1 = await self._call("gripper read_state", g.read_state())
        verdict = self.guard.approve_gripper(target, s1, 0.0, speed=o.gripper_speed)
        if verdict.approved is None:
            raise CalibrationError(f"the safety guard refused the gripper move: {verdict.reject}", EXIT_SAFETY)
        t_cmd = self.clock.now()
        await self._call("gripper move", g.move(verdict.approved))
        travel = abs(verdict.approved.command.width - s1.width)
        speed = verdict.approved.command.speed
        t_end = t_cmd + travel / speed + o.settle_s
        await self.clock.sleep_until(t_end)
        self._watch("wrist", -1)
        return Trial(i, t_start, t_cmd, t_end, np.zeros(3), np.zeros(3), travel)

    async def _control(self) -> None:
        o = self.opts
        with self.clock.participant("calibrate"):
            await self.clock.sleep_until(self.clock.now() + o.warmup_s)
            await self._query_domains()  # known once the first frames arrived
            plan: list[tuple[str, Callable[[int], Awaitable[Trial]], list[Trial]]] = []
            if "arm" not in o.skip:
                plan.append(("arm", self._arm_trial, self.arm_trials))
            if "gripper" not in o.skip:
                plan.append(("gripper", self._gripper_trial, self.gripper_trials))
            for name, run_trial, done in plan:
                failed = 0
                for i in range(o.trials):
                    try:
                        done.append(await run_trial(i))
                        failed = 0
                    except (HalTimeoutError, HalConnectionError) as exc:  # a stall or a loaded machine
                        failed += 1
                        self.notes.append(f"{name} trial {i} skipped: {exc}")
                        log.warning("trial skipped", device=name, trial=i, error=str(exc))
                        if failed >= MAX_FAILED_IN_A_ROW:
                            raise
                        await self.clock.sleep_until(self.clock.now() + o.lead_s + o.settle_s)
                    log.info("trial done", device=name, trial=i)
            self._done = True

    async def _prepare_arm(self) -> None:
        """Arm the robot-side watchdog as the runtime does. A UR3 control script that the
        controller stopped while the other devices were still opening (nobody kicked its
        watchdog yet) is re-uploaded; a protective stop is left to the operator."""
        arm = self.hal.arm
        s = await self._call("arm read_state", arm.read_state())
        if not s.safety_mode.allows_motion:
            raise CalibrationError(
                f"the arm is in safety mode {s.safety_mode.name}: clear it at the teach pendant first", EXIT_SAFETY
            )
        if not s.program_running:
            log.warning("arm control script is not running; re-uploading it before the trials")
            await self._call("arm recovery", arm.clear_protective_stop())
        await self._call("arm set_watchdog", arm.set_watchdog(self.cfg.runtime.watchdog.arm_watchdog_hz))

    async def run(self) -> LatencyCalibration:
        if "arm" not in self.opts.skip:
            await self._prepare_arm()
        tasks: list[asyncio.Task[None]] = []
        with self.clock.hold():
            tasks.append(asyncio.create_task(self._sample_arm(), name="arm-sampler"))
            tasks.append(asyncio.create_task(self._sample_gripper(), name="gripper-sampler"))
            if "cameras" not in self.opts.skip:
                for role, cam in self.hal.cameras.items():
                    tasks.append(asyncio.create_task(self._read_camera(role, cam), name=f"camera-{role}"))
            control = asyncio.create_task(self._control(), name="calibrate")
            await asyncio.sleep(0)
        try:
            done, _ = await asyncio.wait([control, *tasks], return_when=asyncio.FIRST_EXCEPTION)
            for t in done:
                if not t.cancelled() and (exc := t.exception()) is not None:
                    raise exc
        finally:
            self._done = True
            for t in [control, *tasks]:
                t.cancel()
            await asyncio.gather(control, *tasks, return_exceptions=True)
            with contextlib.suppress(HalError, TimeoutError):
                async with asyncio.timeout(self.timeout):
                    await self.hal.arm.stop()
        for stream, n in sorted(self.missed.items()):
            self.notes.append(f"{stream}: {n} reads timed out (not counted)")
        return self.analyse()

    async def _query_domains(self) -> None:
        """RealSense drivers report the clock their frames are stamped with."""
        for role, cam in self.hal.cameras.items():
            status = getattr(cam, "status", None)
            if status is None:
                continue
            with contextlib.suppress(HalError, TimeoutError):
                async with asyncio.timeout(self.timeout + 1.0):
                    st = await status()
                self.domains[role] = str(st.get("timestamp_domain") or "")

    # ------------------------------------------------------------------ analysis
    def _sim_host_times(self, t_device: np.ndarray[Any, np.dtype[np.float64]]) -> np.ndarray[Any, np.dtype[np.float64]]:
        world: Any = self.world
        return np.array([world.host_time_of(float(t)) for t in t_device])

    def _device_to_host(
        self, t_device: np.ndarray[Any, np.dtype[np.float64]], t_host: np.ndarray[Any, np.dtype[np.float64]]
    ) -> tuple[np.ndarray[Any, np.dtype[np.float64]], str]:
        """True host times of the samples and how they were found."""
        if self.world is not None:
            return self._sim_host_times(t_device), "sim clock"
        if np.all(np.abs(t_host - t_device) < 1e-9):
            return t_device.copy(), "no device clock (t_device = t_host)"
        a, b = envelope_offset(t_device, t_host)
        return t_device + a + b * t_device, "device clock via the lower envelope of t_host - t_device (floor 0)"

    def _motion_onsets(
        self,
        name: str,
        trials: list[Trial],
        t_true: np.ndarray[Any, np.dtype[np.float64]],
        signal: Callable[[Trial], Any],
    ) -> dict[int, float]:
        device = "arm" if name.startswith("arm") else "gripper"
        out: dict[int, float] = {}
        for tr in trials:
            faults = self._faults_during(
                self.hal.arm.name if device == "arm" else self.hal.gripper.name, tr.t_start, tr.t_end
            )
            if faults:  # a stall or a fault mid-trial would bias the onset: not counted
                what = "; ".join(f"{f.kind.value}: {f.detail}" for f in faults[:2])
                self.notes.append(f"{name} trial {tr.index}: not counted, the {device} reported {what}")
                continue
            sel = (t_true >= tr.t_start) & (t_true <= tr.t_end)
            fit = fit_ramp(t_true[sel], signal(tr)[sel], tr.t_command, min_excursion=0.3 * tr.excursion)
            if fit.onset is not None:
                out[tr.index] = fit.onset
            else:
                self.notes.append(f"{name} trial {tr.index}: no motion onset ({fit.reason})")
        return out

    def _visual_onsets(self, role: str, trials: list[Trial]) -> dict[int, float]:
        out: dict[int, float] = {}
        frames = self.rec.frames.get(role, [])
        for tr in trials:
            fs = [f for f in frames if f.trial == tr.index and f.motion is not None]
            if len(fs) < 4:
                continue
            t = np.array([f.t_host for f in fs])
            y = motion_signal(np.stack([f.motion for f in fs if f.motion is not None]))
            onset = fit_ramp(t, y, tr.t_command, min_excursion=MIN_IMAGE_MOTION_PX).onset
            if onset is not None:
                out[tr.index] = onset
        return out

    def analyse(self) -> LatencyCalibration:
        hal, backends = self.hal, self.cfg.hal.backends()
        cal: dict[str, Any] = {"cameras": {}}
        arm_onsets: dict[int, float] = {}
        grip_onsets: dict[int, float] = {}
        if self.rec.arm:
            a = np.asarray(self.rec.arm, dtype=np.float64)
            t_true, how = self._device_to_host(a[:, 1], a[:, 0])
            cal["arm_state"] = Estimate.from_values(
                a[:, 0] - t_true,
                method=f"{how}: t_host - t_controller",
                backend=backends["arm"],
                serial=hal.arm.info().serial,
            )
            if self.arm_trials:
                pos = a[:, 2:5]
                arm_onsets = self._motion_onsets(
                    "arm_command", self.arm_trials, t_true, lambda tr: (pos - tr.origin) @ tr.axis
                )
                self._command_entry(
                    cal,
                    "arm_command",
                    self.arm_trials,
                    arm_onsets,
                    "arm",
                    hal.arm.info().serial,
                    "TCP ramp line fit: onset - waypoint start time",
                )
        if self.rec.gripper:
            g = np.asarray(self.rec.gripper, dtype=np.float64)
            t_true, how = self._device_to_host(g[:, 1], g[:, 0])
            cal["gripper_state"] = Estimate.from_values(
                g[:, 0] - t_true,
                method=f"{how}: t_host - t_device",
                backend=backends["gripper"],
                serial=hal.gripper.info().serial,
            )
            if self.gripper_trials:
                width = g[:, 2]
                grip_onsets = self._motion_onsets("gripper_command", self.gripper_trials, t_true, lambda tr: width)
                self._command_entry(
                    cal,
                    "gripper_command",
                    self.gripper_trials,
                    grip_onsets,
                    "gripper",
                    hal.gripper.info().serial,
                    "width ramp line fit: onset - move() call",
                )
        for role, cam in hal.cameras.items():
            if "cameras" in self.opts.skip:
                break
            est = self._camera_estimate(role, cam, arm_onsets, grip_onsets)
            if est is not None:
                cal["cameras"][role] = est
        return LatencyCalibration(
            config=self.source,
            time_mode=self.cfg.runtime.time_mode,
            notes=tuple(self.notes),
            **cal,
        )

    def _command_entry(
        self,
        cal: dict[str, Any],
        name: str,
        trials: list[Trial],
        onsets: dict[int, float],
        slot: str,
        serial: str,
        method: str,
    ) -> None:
        lat = [onsets[tr.index] - tr.t_command for tr in trials if tr.index in onsets]
        if lat:
            cal[name] = Estimate.from_values(lat, method=method, backend=self.cfg.hal.backends()[slot], serial=serial)

    def _camera_estimate(
        self, role: str, cam: Camera, arm_onsets: dict[int, float], grip_onsets: dict[int, float]
    ) -> Estimate | None:
        backend = self.cfg.hal.backends()[f"cameras.{role}"]
        watched, truth, what = (
            (self.gripper_trials, grip_onsets, "fingers opening/closing")
            if role == "wrist"
            else (self.arm_trials, arm_onsets, "arm ramp")
        )
        if watched:
            img = self._visual_onsets(role, watched)
            lat = [img[k] - truth[k] for k in img if k in truth]
            need = min(len(watched), max(MIN_VISUAL_TRIALS, math.ceil(len(watched) / 2)))
            period = 1.0 / cam.rate_hz if cam.rate_hz > 0 else 0.1
            if len(lat) >= need and max(lat) - min(lat) <= 2.0 * period:
                return Estimate.from_values(
                    lat,
                    method=f"image-motion onset ({what}) - true motion onset",
                    backend=backend,
                    serial=cam.serial,
                )
            why = (
                f"image motion seen in {len(lat)} of {len(watched)} {what} trials (need {need})"
                if len(lat) < need
                else f"image-motion onsets disagree by {(max(lat) - min(lat)) * 1e3:.0f} ms (> 2 frames)"
            )
            self.notes.append(f"camera.{role}: {why}; used frame timestamps")
        return self._timestamp_estimate(role, cam, backend)

    def _timestamp_estimate(self, role: str, cam: Camera, backend: str) -> Estimate | None:
        frames = self.rec.frames.get(role, [])
        if not frames:
            self.notes.append(f"camera.{role}: no frames received ({self.rec.camera_errors.get(role, 'no error')})")
            return None
        t_host = np.array([f.t_host for f in frames])
        t_dev = np.array([f.t_device for f in frames])
        if self.world is not None:
            values = t_host - self._sim_host_times(t_dev)
            method = "sim clock: t_host - t_device"
        else:
            values, method = timestamp_offsets(t_host, t_dev, self.domains.get(role, ""))
        return Estimate.from_values(values, method=method, backend=backend, serial=cam.serial)


def timestamp_offsets(
    t_host: np.ndarray[Any, np.dtype[np.float64]], t_device: np.ndarray[Any, np.dtype[np.float64]], domain: str
) -> tuple[np.ndarray[Any, np.dtype[np.float64]], str]:
    """Capture offsets from frame timestamps, by what clock the device stamps with."""
    wall_minus_mono = time.time() - time.monotonic()
    if domain in ("global_time", "system_time"):
        # on a host clock: monotonic (a software device) or the wall clock (librealsense's global time)
        on_mono = abs(float(np.median(t_device - t_host))) < 60.0
        t_cap = t_device if on_mono else t_device - wall_minus_mono
        if domain == "system_time":
            return t_host - t_cap, "system_time stamps are arrival times: capture offset not observable"
        return t_host - t_cap, "device stamps on the host clock (global time): t_host - t_device"
    a, b = envelope_offset(t_device, t_host)
    values = t_host - (t_device + a + b * t_device)
    return (
        values,
        f"{domain or 'device clock'} timestamps: only jitter observable (minimum transport delay counts as 0)",
    )


# --------------------------------------------------------------------------- entry point


async def calibrate(cfg: Config, opts: Options, source: str = "") -> LatencyCalibration:
    """Open the configured HAL, run the trials, return the calibration (nothing is written)."""
    from vista_rt.app import make_clock, open_hal

    clock = make_clock(cfg)
    async with open_hal(cfg, clock) as hal:
        return await Calibrator(cfg, hal, clock, opts, source).run()


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:
        raise CalibrationError(f"{message} (see '{self.prog} --help')", EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="tools/calibrate_latency.py",
        description="Measure camera, arm and gripper latencies (commanded against measured) on the configured "
        "HAL and write the latency calibration file the runtime time-aligns with.",
    )
    p.add_argument("--config", type=Path, metavar="PATH", help="YAML config (default: ./config.yaml, else defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("latency.yaml"),
        metavar="FILE",
        help="calibration file to write (default: latency.yaml)",
    )
    p.add_argument("--trials", type=positive_int, default=5, metavar="N", help="trials per motion (default 5)")
    p.add_argument(
        "--skip",
        action="append",
        default=[],
        choices=SKIPPABLE,
        help="leave out arm motion, gripper motion or cameras (repeatable)",
    )
    p.add_argument(
        "--arm-travel", type=positive_float, default=0.016, metavar="M", help="ramp length (default 0.016 m)"
    )
    p.add_argument("--arm-speed", type=positive_float, default=0.04, metavar="M/S", help="ramp speed (default 0.04)")
    p.add_argument(
        "--gripper-speed", type=positive_float, default=0.01, metavar="M/S", help="finger speed (default 0.01 m/s)"
    )
    p.add_argument("--yes", action="store_true", help="do not ask before moving real hardware")
    p.add_argument("--show", type=Path, metavar="FILE", help="print an existing calibration file and exit")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="warning")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    return p


def print_table(console: Console, cal: LatencyCalibration, title: str) -> None:
    headers = ("entry", "applied ms", "p50 ms", "p99 ms", "spread ms", "n", "method")
    console.table(headers, table_rows(cal), title=title)
    for note in cal.notes:
        console.line(f"note: {note}")


def _confirm(cfg: Config, opts: Options) -> None:
    moves = []
    if "arm" not in opts.skip:
        moves.append(f"the arm ramps {opts.arm_travel * 1e3:.0f} mm along base x and back")
    if "gripper" not in opts.skip:
        moves.append(f"the gripper opens/closes by {cfg.safety.max_gripper_increment * 1e3:.0f} mm")
    if not moves:
        return
    if not sys.stdin.isatty():
        raise CalibrationError("refusing to move real hardware without --yes (stdin is not a terminal)", EXIT_USAGE)
    answer = input(f"{'; '.join(moves)} ({opts.trials} trials each); keep the workspace clear. Continue? [y/N] ")
    if answer.strip().lower() not in ("y", "yes"):
        raise CalibrationError("cancelled by the operator", EXIT_USAGE)


def main(argv: Sequence[str] | None = None, console: Console | None = None) -> int:
    console = console or Console()
    args_list = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args_list
    try:
        args = build_parser().parse_args(args_list)
        from vista_rt.logs import configure_logging

        configure_logging(args.log_level, "console")
        if args.show is not None:
            print_table(console, load_latency(args.show), f"latency calibration {args.show}")
            return EXIT_OK
        cfg = load_config(args.config, args.set)
        source = str(resolve_config_path(args.config) or "built-in defaults")
        if args.set:
            source += " + " + " ".join(f"--set {s}" for s in args.set)
        opts = Options(
            trials=args.trials,
            arm_travel=args.arm_travel,
            arm_speed=args.arm_speed,
            gripper_speed=args.gripper_speed,
            skip=frozenset(args.skip),
        )
        out = Path(args.out)
        if not out.parent.is_dir():
            raise CalibrationError(f"--out {out}: directory {out.parent} does not exist", EXIT_USAGE)
        if not cfg.hal.is_sim and not args.yes:
            _confirm(cfg, opts)
        os.environ.setdefault("MUJOCO_GL", "egl")
        t0 = time.perf_counter()
        cal = asyncio.run(calibrate(cfg, opts, source))
        save_latency(out, cal)
        print_table(console, cal, f"latency calibration ({time.perf_counter() - t0:.1f} s) -> {out}")
        return EXIT_INCOMPLETE if _incomplete(cal, cfg, opts) else EXIT_OK
    except KeyboardInterrupt:
        sys.stderr.write(f"{PROG}: interrupted\n")
        return 130
    except (CalibrationError, ConfigError, LatencyError, HalError) as exc:
        code, prefix = _classify(exc)
        if debug:
            import traceback

            sys.stderr.write("".join(traceback.format_exception(exc)))
        for line in str(exc).splitlines() or [""]:
            sys.stderr.write(f"{PROG}: error: {prefix}{line}\n")
        return code


def _classify(exc: Exception) -> tuple[int, str]:
    """Exit code and message prefix of an error that ends the run."""
    if isinstance(exc, CalibrationError):
        return exc.exit_code, ""
    if isinstance(exc, ProtectiveStopError):
        return EXIT_SAFETY, "safety: "
    if isinstance(exc, HalConfigError):
        return EXIT_USAGE, ""
    if isinstance(exc, HalError):
        return EXIT_HAL, "hardware: "
    return EXIT_USAGE, ""


def _incomplete(cal: LatencyCalibration, cfg: Config, opts: Options) -> bool:
    """Whether an entry that was asked for could not be measured."""
    wanted = ["arm_state", "gripper_state"]
    if "arm" not in opts.skip:
        wanted.append("arm_command")
    if "gripper" not in opts.skip:
        wanted.append("gripper_command")
    if any(getattr(cal, name) is None for name in wanted):
        return True
    roles = [r for r, c in (("global", cfg.hal.cameras.global_), ("wrist", cfg.hal.cameras.wrist)) if c is not None]
    return "cameras" not in opts.skip and any(r not in cal.cameras for r in roles)


if __name__ == "__main__":
    sys.exit(main())
