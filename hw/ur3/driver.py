"""The UR3 driver: the only owner of ur_rtde's interfaces, living in a ProcessHost child.

:func:`make_driver` is the ProcessHost factory. The driver constructs
``RTDEReceiveInterface``, ``RTDEControlInterface`` (which uploads ur_rtde's control script) and
a ``DashboardClient``; enables the robot-side watchdog; and from then on ProcessHost calls
:meth:`UR3Driver.cycle` at the controller rate. Each cycle:

1. drain the parent's commands (waypoints, stop) from shared memory;
2. evaluate the :class:`hw.interp.PoseInterpolator` and :class:`hw.interp.RateLimiter` and,
   while the parent keeps kicking, send ``servoL`` (or ``kickWatchdog`` when idle) at a fixed
   grid time; once the parent's kicks go stale the driver sends nothing, so the controller's
   own watchdog stops the arm;
3. read the measured state, judge freshness by the controller timestamp, detect faults and
   publish the state record; every fault edge goes to the parent on the fault pipe at once.

ProcessHost wakes the cycle through a selector whose timeout has millisecond granularity, so
the wake-up is up to ~1 ms late. The driver therefore keeps its own send grid a fixed margin
behind ProcessHost's schedule and sleeps (``time.sleep``, sub-millisecond) to it before each
``servoL``: the stream keeps the controller period to within the OS sleep accuracy.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from collections import deque
from types import FrameType
from typing import Any

import numpy as np
import structlog
from scipy.spatial.transform import Rotation

from hw import errors
from hw.interp import PoseInterpolator, RateLimiter
from hw.types import ArmLimits, FaultKind, FloatArray, RobotMode, SafetyMode, Waypoint
from hw.ur3 import constants as C
from hw.ur3.channels import Channels, CommandKind, DriverSpec, FaultRecord, fault_mask

log = structlog.get_logger(__name__)

RECEIVE_VARIABLES = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "actual_TCP_speed",
    "actual_TCP_force",
    "robot_mode",
    "safety_mode",
    "runtime_state",
]

_PROGRAM_START_TIMEOUT_S = 3.0
_UNLOCK_TIMEOUT_S = 1.0
_RT_PRIORITY = 20
_GRID_MARGIN_S = 1.5e-3  # > ProcessHost's wake-up rounding (1 ms) plus scheduling noise
_SEND_LOG = 100_000


def make_driver(spec: DriverSpec) -> UR3Driver:
    """ProcessHost factory (module level, so it pickles for the spawn start method)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when we stop
    driver = UR3Driver(spec)
    signal.signal(signal.SIGTERM, driver.on_sigterm)
    _raise_priority(spec.name)
    return driver


def _raise_priority(name: str) -> None:
    """Real-time priority for this thread only (the cycle); ur_rtde's own threads keep theirs.

    Needs CAP_SYS_NICE (or an rtprio limit); without it the cycle runs at normal priority.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_RT_PRIORITY))
        log.info("ur3.driver.realtime_priority", device=name, policy="SCHED_FIFO", priority=_RT_PRIORITY)
    except (PermissionError, OSError, AttributeError) as exc:
        log.info("ur3.driver.normal_priority", device=name, reason=str(exc))


def _enum_or_undefined(value: int) -> SafetyMode:
    try:
        return SafetyMode(value)
    except ValueError:
        return SafetyMode.UNDEFINED


def limits_of(cfg_limits: Any) -> ArmLimits:
    return ArmLimits(
        max_tcp_speed=cfg_limits.max_tcp_speed,
        max_tcp_accel=cfg_limits.max_tcp_accel,
        max_tcp_angular_speed=cfg_limits.max_tcp_angular_speed,
        max_tcp_angular_accel=cfg_limits.max_tcp_angular_accel,
    )


def stopping_pose(pose: FloatArray, velocity: FloatArray, limits: ArmLimits) -> FloatArray:
    """Where a TCP moving at ``velocity`` comes to rest when it brakes at the limits."""
    out = np.asarray(pose, dtype=np.float64).copy()
    v, w = velocity[:3], velocity[3:]
    out[:3] += v * float(np.linalg.norm(v)) / (2.0 * limits.max_tcp_accel)
    turn = w * float(np.linalg.norm(w)) / (2.0 * limits.max_tcp_angular_accel)
    out[3:] = (Rotation.from_rotvec(turn) * Rotation.from_rotvec(out[3:])).as_rotvec()
    return out


class UR3Driver:
    def __init__(self, spec: DriverSpec) -> None:
        import dashboard_client
        import rtde_control
        import rtde_receive

        self.spec = spec
        cfg = spec.cfg
        self.cfg = cfg
        self.name = spec.name
        self.dt = 1.0 / spec.frequency_hz
        self.limits = limits_of(cfg.limits)
        self._faults_conn = spec.faults
        self._channels = Channels.attach(spec)
        self._closing = False
        self._sigterm = False
        host = cfg.host
        # Receive first: against a peer that accepts and never answers it blocks in the RTDE
        # handshake (holding the GIL), which ProcessHost bounds by killing this process.
        try:
            self._recv = rtde_receive.RTDEReceiveInterface(host, spec.frequency_hz, RECEIVE_VARIABLES)
            self._ctrl = rtde_control.RTDEControlInterface(host, spec.frequency_hz)
        except RuntimeError as exc:
            raise errors.HalConnectionError(f"cannot connect to the UR controller at {host}: {exc}") from exc
        self._dash = dashboard_client.DashboardClient(host, cfg.dashboard_port)
        self._dash.connect()
        self.polyscope = self._dash.polyscopeVersion()
        self.serial = self._serial_number()
        self.model = self._robot_model()
        if any(cfg.tcp_offset) and not self._ctrl.setTcp(list(cfg.tcp_offset)):
            raise errors.HalConnectionError("the UR controller refused setTcp(tcp_offset)")
        self._kick_window = 1.0 / cfg.watchdog_min_frequency_hz
        if not self._ctrl.setWatchdog(cfg.watchdog_min_frequency_hz):
            raise errors.HalConnectionError("the UR controller refused setWatchdog: is the control script running?")
        self._settle()
        self._interp = PoseInterpolator()
        self._limiter = RateLimiter(self.limits, self.dt)
        self._streaming = False
        self._setpoint = np.zeros(6)
        self._grid: float | None = None
        self._sends: deque[float] = deque(maxlen=_SEND_LOG)
        self._overruns = 0
        self._wake: deque[float] = deque(maxlen=_SEND_LOG)
        self._cmd_seq = 0
        self._t_ready = time.monotonic()
        self._kicks_stale_logged = False
        self._active: set[FaultKind] = set()
        self._last_tc = math.nan
        self._t_fresh = time.monotonic()
        self._state = self._read_state(time.monotonic())
        self._reseed(time.monotonic())
        self._publish(time.monotonic())

    # ------------------------------------------------------------------ dashboard facts
    def _serial_number(self) -> str:
        try:
            return str(self._dash.getSerialNumber())
        except RuntimeError:  # PolyScope < 5.6 has no "get serial number"
            return ""

    def _robot_model(self) -> str:
        if not self._dash.polyscopeVersion().startswith("5."):
            return "UR3"
        text = str(self._dash.getRobotModel()).strip()
        return text or "UR3"

    def info(self) -> dict[str, Any]:
        return {
            "polyscope": self.polyscope,
            "serial": self.serial,
            "model": self.model,
            "frequency_hz": 1.0 / self.dt,
        }

    # ------------------------------------------------------------------ the cycle
    def cycle(self) -> None:
        try:
            self._cycle()
        except RuntimeError as exc:  # ur_rtde reports a broken link this way ("unable to get state data")
            now = time.monotonic()
            if FaultKind.DISCONNECTED not in self._active:
                self._send_fault(FaultRecord(FaultKind.DISCONNECTED.value, True, f"ur_rtde: {exc}", now))
                self._active.add(FaultKind.DISCONNECTED)
            self._streaming = False

    def _cycle(self) -> None:
        now = time.monotonic()
        self._drain_commands(now)
        t_send = self._next_send_time(now)
        kicks_ok = now - self._last_kick() <= self._kick_window
        healthy = not self._active
        if not kicks_ok and not self._kicks_stale_logged:
            log.warning("ur3.driver.parent_stopped_kicking", device=self.name, effect="robot watchdog stops the arm")
            self._kicks_stale_logged = True
        elif kicks_ok:
            self._kicks_stale_logged = False
        if not kicks_ok:
            self._streaming = False
        elif healthy and self._streaming:
            target = self._interp.sample(t_send)
            self._setpoint = self._limiter.step(target)
            wait = t_send - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self._sends.append(time.monotonic())
            ok = self._ctrl.servoL(self._setpoint.tolist(), 0.0, 0.0, self.dt, self.cfg.lookahead_time, self.cfg.gain)
            if not ok:
                self._streaming = False
        elif healthy:
            self._ctrl.kickWatchdog()
        after = time.monotonic()
        self._state = self._read_state(after)
        self._detect_faults(after)
        self._publish(after)

    def _next_send_time(self, now: float) -> float:
        period = self.dt
        if self._grid is None:
            self._grid = now + min(_GRID_MARGIN_S, 0.6 * period)
        self._wake.append(now - self._grid)
        while self._grid + 0.5 * period < now:  # ProcessHost skipped cycles: skip grid points
            self._grid += period
            self._overruns += 1
        t = max(self._grid, now)
        self._grid += period
        return t

    def _last_kick(self) -> float:
        e = self._channels.kicks.latest()
        return max(self._t_ready, e.t) if e is not None else self._t_ready

    def _drain_commands(self, now: float) -> None:
        ring = self._channels.commands
        n = ring.count
        for seq in range(max(self._cmd_seq, n - ring.capacity), n):
            e = ring.get(seq)
            if e is None:
                continue
            kind = int(e["kind"])
            if kind == CommandKind.STOP:
                self._hold(now)
            elif kind == CommandKind.WAYPOINTS and not self._active:
                k = int(e["n"])
                wps = [Waypoint(t=float(e["times"][i]), pose=e["poses"][i]) for i in range(k)]
                if not self._streaming:
                    self._reseed(now)
                    self._streaming = True
                self._interp.schedule(wps, now)
        self._cmd_seq = n

    def _reseed(self, now: float) -> None:
        """Start from the measured pose: interpolator and limiter at rest there (no jump)."""
        pose = np.asarray(self._state["tcp_pose"], dtype=np.float64)
        self._interp.seed(now, pose)
        self._limiter.reset(pose)
        self._setpoint = pose.copy()

    def _hold(self, now: float) -> None:
        """Stop: brake along the current setpoint velocity to rest, then hold there."""
        if not self._streaming:
            return
        stop = stopping_pose(self._limiter.pose, self._limiter.velocity, self.limits)
        self._interp.seed(now, stop)

    # ------------------------------------------------------------------ state and faults
    def _read_state(self, now: float) -> dict[str, Any]:
        r = self._recv
        t_c = float(r.getTimestamp())
        if t_c != self._last_tc:
            self._last_tc = t_c
            self._t_fresh = now
        runtime = int(r.getRuntimeState())
        return {
            "t_controller": t_c,
            "tcp_pose": np.asarray(r.getActualTCPPose(), dtype=np.float64),
            "joints": np.asarray(r.getActualQ(), dtype=np.float64),
            "tcp_speed": np.asarray(r.getActualTCPSpeed(), dtype=np.float64),
            "tcp_force": np.asarray(r.getActualTCPForce(), dtype=np.float64),
            "robot_mode": int(r.getRobotMode()),
            "safety_mode": int(r.getSafetyMode()),
            "runtime_state": runtime,
            "program_running": runtime == C.RuntimeState.PLAYING,
            "connected": bool(r.isConnected()) and bool(self._ctrl.isConnected()),
            "fresh": now - self._t_fresh <= self.cfg.state_stale_s,
        }

    def _detect_faults(self, now: float) -> None:
        s = self._state
        found: dict[FaultKind, str] = {}
        safety = _enum_or_undefined(s["safety_mode"])
        if safety == SafetyMode.PROTECTIVE_STOP:
            found[FaultKind.PROTECTIVE_STOP] = "protective stop; the control script stopped"
        elif not safety.allows_motion:
            found[FaultKind.SAFETY_MODE] = f"safety mode {safety.name} forbids motion"
        if not s["program_running"] and not found and not self._closing:
            try:
                mode = RobotMode(s["robot_mode"]).name
            except ValueError:
                mode = str(s["robot_mode"])
            found[FaultKind.PROGRAM_STOPPED] = (
                f"control script not running (runtime state {s['runtime_state']}, robot mode {mode})"
            )
        if not s["connected"]:
            found[FaultKind.DISCONNECTED] = "RTDE connection to the controller is down"
        if not s["fresh"]:
            age = now - self._t_fresh
            found[FaultKind.STALE] = f"controller timestamp has not advanced for {age * 1e3:.0f} ms"
        for kind in found.keys() - self._active:
            self._send_fault(FaultRecord(kind.value, True, found[kind], now))
        for kind in self._active - found.keys():
            self._send_fault(FaultRecord(kind.value, False, "cleared", now))
        if found and not self._active:
            self._streaming = False
        self._active = set(found)

    def _send_fault(self, rec: FaultRecord) -> None:
        if rec.active:
            log.warning("ur3.driver.fault", device=self.name, kind=rec.kind, detail=rec.detail)
        try:
            self._faults_conn.send(rec)
        except (BrokenPipeError, OSError):
            pass  # the parent is gone; ProcessHost's loop sees the closed pipe and ends us

    def _publish(self, now: float) -> None:
        s = self._state
        self._channels.state.write(
            now,
            t_controller=s["t_controller"],
            tcp_pose=s["tcp_pose"],
            joints=s["joints"],
            tcp_speed=s["tcp_speed"],
            tcp_force=s["tcp_force"],
            setpoint=self._setpoint,
            robot_mode=s["robot_mode"],
            safety_mode=s["safety_mode"],
            runtime_state=s["runtime_state"],
            program_running=s["program_running"],
            connected=s["connected"],
            fresh=s["fresh"],
            streaming=self._streaming,
            faults=fault_mask(self._active),
        )

    # ------------------------------------------------------------------ calls from the parent
    def _settle(self) -> None:
        """After a non-realtime command the script reports ready again one cycle after
        ur_rtde's clear; wait for that here, or the next servoL busy-waits for it."""
        time.sleep(3.0 * self.dt)

    def set_watchdog(self, min_frequency_hz: float) -> bool:
        ok = bool(self._ctrl.setWatchdog(min_frequency_hz))
        self._settle()
        if ok:
            self._kick_window = 1.0 / min_frequency_hz
        return ok

    def recover(self) -> dict[str, Any]:
        """Operator recovery: unlock a protective stop, re-upload the control script, re-seed."""
        s = self._read_state(time.monotonic())
        if not s["connected"] or not s["fresh"]:
            raise errors.HalConnectionError("controller link is down or stale: close and reopen the arm")
        safety = _enum_or_undefined(s["safety_mode"])
        if safety == SafetyMode.PROTECTIVE_STOP:
            # ur_rtde 1.6.5's binding returns None here: judge by the safety mode instead
            self._dash.unlockProtectiveStop()
            if not self._wait_safety_clear(_UNLOCK_TIMEOUT_S):
                raise errors.ProtectiveStopError(
                    "the controller did not unlock the protective stop (UR allows it 5 s after the stop); retry"
                )
        elif not safety.allows_motion:
            raise errors.DeviceFaultError(f"safety mode {safety.name} must be cleared at the teach pendant first")
        self._dash.closeSafetyPopup()
        if s["robot_mode"] != RobotMode.RUNNING:
            raise errors.DeviceFaultError(
                f"robot mode is {s['robot_mode']}, not RUNNING: power on and release the brakes at the pendant"
            )
        deadline = time.monotonic() + _PROGRAM_START_TIMEOUT_S
        if not self._ctrl.isProgramRunning():
            if not self._ctrl.reuploadScript():
                raise errors.DeviceFaultError("re-uploading the control script failed")
            while not self._ctrl.isProgramRunning():
                if time.monotonic() > deadline:
                    raise errors.HalTimeoutError(
                        f"control script did not start within {_PROGRAM_START_TIMEOUT_S:.0f} s"
                    )
                time.sleep(0.005)
        if not self._ctrl.setWatchdog(1.0 / self._kick_window):
            raise errors.HalConnectionError("the UR controller refused setWatchdog after the re-upload")
        self._settle()
        now = time.monotonic()
        self._t_ready = now  # a fresh grace window for the parent's kicks
        self._state = self._read_state(now)
        self._streaming = False
        self._reseed(now)
        self._detect_faults(now)
        self._publish(now)
        return {"pose": self._setpoint.tolist(), "faults": sorted(k.value for k in self._active)}

    def _wait_safety_clear(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            mode = _enum_or_undefined(int(self._recv.getSafetyMode()))
            if mode.allows_motion:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)

    def stats(self, clear: bool = False) -> dict[str, Any]:
        out = {
            "servo_sends": list(self._sends),
            "wake_late": list(self._wake),
            "overruns": self._overruns,
            "frequency_hz": 1.0 / self.dt,
        }
        if clear:
            self._sends.clear()
            self._wake.clear()
            self._overruns = 0
        return out

    # ------------------------------------------------------------------ shutdown
    def on_sigterm(self, signum: int, frame: FrameType | None) -> None:
        """SIGTERM (e.g. the parent exited without closing us): leave through close()."""
        if self._sigterm:
            return
        self._sigterm = True
        raise SystemExit(0)

    def close(self) -> None:
        """servoStop, stopScript, disconnect; then leave without ur_rtde's destructors.

        When the controller link is already dead or stale, ur_rtde's stop calls would wait for
        replies that never come (servoStop waits up to 300 s), so they are skipped: the
        robot-side watchdog stops the arm.
        """
        self._closing = True
        link_ok = bool(self._state.get("connected")) and bool(self._state.get("fresh"))
        try:
            s = self._read_state(time.monotonic())
            link_ok = bool(s["connected"]) and bool(s["fresh"])
            if link_ok:
                if s["program_running"]:
                    self._ctrl.servoStop(self.limits.max_tcp_accel)
                    self._ctrl.stopScript()
                self._ctrl.disconnect()
                self._recv.disconnect()
                self._dash.disconnect()
            else:
                log.warning("ur3.driver.close_without_controller", device=self.name)
            self._channels.close()
        except Exception as exc:  # shutting down: log and leave
            log.error("ur3.driver.close_failed", device=self.name, error=str(exc))
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            # ur_rtde's destructors disconnect again (0.5 s sleep each) or block on a dead
            # link; everything that matters is done, so end the process here.
            os._exit(0)
