"""UR3 arm backend over ur_rtde: the event-loop side.

Nothing here touches ur_rtde. The driver (:mod:`hw.ur3.driver`) owns every ur_rtde object in a
:class:`hw.isolation.ProcessHost` child started with ``spawn``; this class talks to it through
shared memory (state, commands, watchdog kicks), a fault pipe watched with
``loop.add_reader``, and ProcessHost calls with timeouts for the rare operations (recovery,
watchdog setup). ``servo``, ``stop``, ``kick_watchdog`` and ``read_state`` never wait for the
child, so a stalled controller or a hung driver cannot delay the event loop.

Exit paths: ``close()`` stops the motion and lets the driver run ``servoStop``,
``stopScript`` and ``disconnect``. If this process dies instead (SIGTERM, SIGKILL, an
unhandled error), the driver sees its pipe close and runs the same shutdown; on SIGTERM from
multiprocessing's exit handler it does too. If the driver itself hangs, it is killed and the
controller's watchdog (``setWatchdog``, enabled at open) stops the arm once the kicks stop.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import importlib.util
import multiprocessing as mp
import os
import re
import signal
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import structlog

from hw import errors
from hw.commands import Approved, require_approved
from hw.config import UR3ArmConfig
from hw.interfaces import Arm, ServoCommand
from hw.isolation import ProcessHost
from hw.registry import BuildContext
from hw.types import ArmLimits, ArmState, DeviceFault, DeviceInfo, FaultKind, RobotMode, SafetyMode
from hw.ur3 import constants as C
from hw.ur3.channels import MAX_WAYPOINTS, Channels, CommandKind, DriverSpec, FaultRecord
from hw.ur3.driver import limits_of, make_driver

log = structlog.get_logger(__name__)

if importlib.util.find_spec("rtde_control") is None:  # the driver imports it in its process
    raise ModuleNotFoundError("No module named 'rtde_control'", name="rtde_control")

_VERSION_RE = re.compile(rb"(\d+)\.(\d+)\.(\d+)\.(\d+)")
_CALL_TIMEOUT_S = 1.0
_RECOVER_TIMEOUT_S = 8.0
_CLOSE_TIMEOUT_S = 5.0


def _enum_or(cls: type[Any], value: int, default: Any) -> Any:
    try:
        return cls(value)
    except ValueError:
        return default


async def probe_polyscope(host: str, port: int, timeout: float) -> tuple[int, int, int, int]:
    """Ask the dashboard server for the PolyScope version (no ur_rtde; bounded by ``timeout``)."""
    try:
        async with asyncio.timeout(timeout):
            reader, writer = await asyncio.open_connection(host, port)
            try:
                await reader.readline()  # greeting
                writer.write(b"PolyscopeVersion\n")
                await writer.drain()
                line = await reader.readline()
            finally:
                writer.close()
                with contextlib.suppress(OSError):
                    await writer.wait_closed()
    except TimeoutError:
        raise errors.HalTimeoutError(
            f"UR dashboard server at {host}:{port} did not answer within {timeout:.1f} s (controller stalled?)"
        ) from None
    except OSError as exc:
        raise errors.HalConnectionError(
            f"cannot reach the UR dashboard server at {host}:{port}: {exc.strerror or exc}"
        ) from exc
    m = _VERSION_RE.search(line)
    if m is None:
        raise errors.HalConnectionError(f"UR dashboard server at {host}:{port} sent no PolyScope version: {line!r}")
    major, minor, bugfix, build = (int(g) for g in m.groups())
    return major, minor, bugfix, build


class UR3Arm(Arm):
    """A UR3 (CB3 or e-Series) servoed over ur_rtde 1.6.5."""

    def __init__(self, name: str, cfg: UR3ArmConfig) -> None:
        super().__init__(name)
        self.cfg = cfg
        self._limits: ArmLimits = limits_of(cfg.limits)
        self._frequency_hz = 0.0
        self._host: ProcessHost | None = None
        self._channels: Channels | None = None
        self._faults_r: Connection | None = None
        self._faults_w: Connection | None = None
        self._monitor: asyncio.Task[None] | None = None
        self._active: dict[FaultKind, DeviceFault] = {}
        self._host_faults: set[FaultKind] = set()
        self._recovering = False
        self._info = DeviceInfo(kind="arm", backend="ur3", model="UR3", serial="", extra={"host": cfg.host})
        self._validate()

    @classmethod
    def from_config(cls, name: str, cfg: UR3ArmConfig, ctx: BuildContext) -> UR3Arm:
        if ctx.lockstep:
            raise errors.HalConfigError("the ur3 arm runs in real time only; lockstep needs the sim backends")
        return cls(name, cfg)

    def _validate(self) -> None:
        cfg = self.cfg
        fixed = {"rtde_port": (cfg.rtde_port, C.RTDE_PORT), "script_port": (cfg.script_port, C.SCRIPT_PORT)}
        fixed["dashboard_port"] = (cfg.dashboard_port, C.DASHBOARD_PORT)
        for key, (got, want) in fixed.items():
            if got != want:
                raise errors.HalConfigError(
                    f"{key} is {got}, but ur_rtde 1.6.5 always connects to {want}; remove it from the config",
                    device=self.name,
                )
        f = cfg.frequency_hz
        if f != -1 and not 0 < f <= C.E_SERIES_RATE_HZ:
            raise errors.HalConfigError(
                f"frequency_hz is {f}; expected -1 (125 Hz CB3 / 500 Hz e-Series) or a rate in (0, 500]",
                device=self.name,
            )

    # ------------------------------------------------------------------ properties
    @property
    def limits(self) -> ArmLimits:
        return self._limits

    @property
    def frequency_hz(self) -> float:
        """The servo rate chosen at open (0 before)."""
        return self._frequency_hz

    @property
    def active_faults(self) -> frozenset[FaultKind]:
        return frozenset(self._active)

    def info(self) -> DeviceInfo:
        return self._info

    # ------------------------------------------------------------------ lifecycle
    async def _open(self) -> None:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        deadline = loop.time() + cfg.connect_timeout_s
        freq = cfg.frequency_hz
        if freq == -1:
            version = await probe_polyscope(cfg.host, cfg.dashboard_port, cfg.connect_timeout_s)
            freq = C.CB3_RATE_HZ if version[0] <= C.CB3_MAJOR_VERSION else C.E_SERIES_RATE_HZ
        self._frequency_hz = freq
        channels = Channels.create(self.name)
        self._channels = channels
        ctx = mp.get_context("spawn")
        self._faults_r, self._faults_w = ctx.Pipe(duplex=False)
        state_shm, command_shm, kick_shm = channels.names
        spec = DriverSpec(self.name, cfg, freq, state_shm, command_shm, kick_shm, self._faults_w)
        host = ProcessHost(
            self.name,
            functools.partial(make_driver, spec),
            start_timeout=max(0.1, deadline - loop.time()),
            call_timeout=_CALL_TIMEOUT_S,
            cycle_hz=freq,
        )
        self._host = host
        try:
            await host.start()
            self._faults_w.close()  # the child holds its own end now
            self._faults_w = None
            loop.add_reader(self._faults_r.fileno(), self._on_faults_readable)
            channels.kicks.write(time.monotonic(), count=0)
            info = await host.call("info")
        except BaseException:
            await self._teardown()
            raise
        self._info = DeviceInfo(
            kind="arm",
            backend="ur3",
            model=str(info["model"]),
            serial=str(info["serial"]),
            firmware=str(info["polyscope"]),
            extra={"host": cfg.host, "frequency_hz": f"{freq:g}", "driver_pid": str(host.pid)},
        )
        self._monitor = asyncio.create_task(self._watch_driver(), name=f"{self.name}-driver-monitor")
        log.info("ur3.opened", device=self.name, frequency_hz=freq, polyscope=info["polyscope"], pid=host.pid)

    async def _close(self) -> None:
        host = self._host
        if host is not None and host.alive and self._channels is not None:
            self._write_command(CommandKind.STOP)
        await self._teardown()

    async def _teardown(self) -> None:
        if self._monitor is not None:
            self._monitor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._monitor
            self._monitor = None
        if self._faults_r is not None:
            with contextlib.suppress(ValueError, OSError):
                asyncio.get_running_loop().remove_reader(self._faults_r.fileno())
        host, self._host = self._host, None
        if host is not None:
            unresponsive = host.hung or FaultKind.STALE in self._host_faults
            if unresponsive and host.pid is not None:
                # a hung driver may hold the GIL in ur_rtde and ignore SIGTERM, and
                # ProcessHost.kill() would then block the loop in join(); SIGKILL ends it at once
                with contextlib.suppress(ProcessLookupError):
                    os.kill(host.pid, signal.SIGKILL)
                await asyncio.sleep(0.01)
            await host.close(timeout=_CLOSE_TIMEOUT_S)
        for conn in (self._faults_r, self._faults_w):
            if conn is not None:
                conn.close()
        self._faults_r = self._faults_w = None
        if self._channels is not None:
            self._channels.close()
            self._channels = None

    # ------------------------------------------------------------------ faults
    def _on_faults_readable(self) -> None:
        conn = self._faults_r
        if conn is None:
            return
        try:
            while conn.poll():
                rec: FaultRecord = conn.recv()
                self._on_record(rec)
        except (EOFError, OSError):
            with contextlib.suppress(ValueError, OSError):
                asyncio.get_running_loop().remove_reader(conn.fileno())
            self._raise_fault(FaultKind.DISCONNECTED, "UR3 driver process exited", time.monotonic())

    def _on_record(self, rec: FaultRecord) -> None:
        kind = FaultKind(rec.kind)
        if rec.active:
            self._raise_fault(kind, rec.detail, rec.t)
        else:
            self._active.pop(kind, None)

    def _raise_fault(self, kind: FaultKind, detail: str, t: float) -> None:
        if kind in self._active:
            return
        fault = DeviceFault(device=self.name, kind=kind, detail=detail, t_host=t)
        self._active[kind] = fault
        log.warning("ur3.fault", device=self.name, kind=kind.value, detail=detail)
        self._emit_fault(fault)

    async def _watch_driver(self) -> None:
        """Faults only the parent can see: the driver stopped publishing, or it exited."""
        period = min(self.cfg.state_stale_s / 2.0, 1.0 / self._frequency_hz)
        while True:
            await asyncio.sleep(period)
            host, channels = self._host, self._channels
            if host is None or channels is None:
                return
            now = time.monotonic()
            if not host.alive and not host.hung:
                self._raise_fault(FaultKind.DISCONNECTED, "UR3 driver process is not running", now)
                return
            e = channels.state.latest()
            age = now - e.t if e is not None else float("inf")
            if self._recovering or age <= self.cfg.state_stale_s:
                if FaultKind.STALE in self._host_faults:
                    self._host_faults.discard(FaultKind.STALE)
                    if e is not None and int(e["fresh"]):
                        self._active.pop(FaultKind.STALE, None)
                continue
            if FaultKind.STALE not in self._host_faults:
                self._host_faults.add(FaultKind.STALE)
                self._raise_fault(
                    FaultKind.STALE, f"UR3 driver has not published state for {age * 1e3:.0f} ms (hung?)", now
                )

    # ------------------------------------------------------------------ state
    def _latest(self) -> Any:
        channels = self._channels
        if channels is None:
            raise errors.DeviceClosedError("device is not open", device=self.name)
        e = channels.state.latest()
        if e is None:
            raise errors.HalTimeoutError("no state from the UR3 driver yet", device=self.name)
        return e

    async def read_state(self) -> ArmState:
        self._check_open()
        e = self._latest()
        return ArmState(
            t_controller=float(e["t_controller"]),
            t_host=e.t,
            tcp_pose=e["tcp_pose"],
            joints=e["joints"],
            tcp_speed=e["tcp_speed"],
            tcp_force=e["tcp_force"],
            safety_mode=_enum_or(SafetyMode, int(e["safety_mode"]), SafetyMode.UNDEFINED),
            robot_mode=_enum_or(RobotMode, int(e["robot_mode"]), RobotMode.NO_CONTROLLER),
            program_running=bool(e["program_running"]),
            connected=bool(e["connected"]) and bool(e["fresh"]),
        )

    # ------------------------------------------------------------------ motion
    def _check_can_move(self) -> None:
        e = self._latest()
        if FaultKind.PROTECTIVE_STOP in self._active or int(e["safety_mode"]) == SafetyMode.PROTECTIVE_STOP:
            raise errors.ProtectiveStopError(
                "refused servo: the arm is in a protective stop; an operator must call clear_protective_stop()",
                device=self.name,
            )
        for kind in (FaultKind.DISCONNECTED, FaultKind.STALE):
            if kind in self._active:
                raise errors.HalConnectionError(
                    f"refused servo: {self._active[kind].detail}; close and reopen the arm", device=self.name
                )
        if self._active:
            fault = next(iter(self._active.values()))
            raise errors.DeviceFaultError(
                f"refused servo: {fault.kind.value} ({fault.detail}); recover with clear_protective_stop()",
                device=self.name,
            )

    async def servo(self, command: Approved[ServoCommand]) -> None:
        cmd = require_approved(command, ServoCommand, self.name)
        self._check_open()
        self._check_can_move()
        if not cmd.waypoints:
            return
        ts = np.array([w.t for w in cmd.waypoints], dtype=np.float64)
        poses = np.array([np.asarray(w.pose, dtype=np.float64).reshape(-1) for w in cmd.waypoints])
        if poses.ndim != 2 or poses.shape[1] != 6 or not np.all(np.isfinite(poses)) or not np.all(np.isfinite(ts)):
            raise ValueError(f"{self.name}: servo waypoints must have finite times and 6-number poses [x,y,z,rx,ry,rz]")
        order = np.argsort(ts, kind="stable")
        ts, poses = ts[order], poses[order]
        for i in range(0, len(ts), MAX_WAYPOINTS):
            self._write_command(CommandKind.WAYPOINTS, ts[i : i + MAX_WAYPOINTS], poses[i : i + MAX_WAYPOINTS])

    def _write_command(
        self, kind: CommandKind, ts: np.ndarray[Any, Any] | None = None, poses: np.ndarray[Any, Any] | None = None
    ) -> None:
        channels = self._channels
        if channels is None:
            raise errors.DeviceClosedError("device is not open", device=self.name)
        t_buf = np.zeros(MAX_WAYPOINTS)
        p_buf = np.zeros((MAX_WAYPOINTS, 6))
        n = 0
        if ts is not None and poses is not None:
            n = len(ts)
            t_buf[:n] = ts
            p_buf[:n] = poses
        channels.commands.write(time.monotonic(), kind=int(kind), n=n, times=t_buf, poses=p_buf)

    async def stop(self) -> None:
        self._check_open()
        self._write_command(CommandKind.STOP)

    async def clear_protective_stop(self) -> None:
        self._check_open()
        host = self._host
        if host is None:
            raise errors.DeviceClosedError("device is not open", device=self.name)
        self._recovering = True
        try:
            result = await host.call("recover", timeout=_RECOVER_TIMEOUT_S)
        finally:
            self._recovering = False
        for kind in [k for k in self._active if k.value not in result["faults"]]:
            del self._active[kind]
        log.info("ur3.recovered", device=self.name, pose=result["pose"])

    async def set_watchdog(self, min_frequency_hz: float) -> None:
        self._check_open()
        if not min_frequency_hz > 0:
            raise ValueError(f"{self.name}: watchdog frequency must be > 0 Hz, got {min_frequency_hz}")
        host = self._host
        if host is None:
            raise errors.DeviceClosedError("device is not open", device=self.name)
        if not await host.call("set_watchdog", float(min_frequency_hz)):
            raise errors.DeviceFaultError("the controller refused setWatchdog (control script not running?)")

    async def kick_watchdog(self) -> None:
        self._check_open()
        channels = self._channels
        if channels is None:
            raise errors.DeviceClosedError("device is not open", device=self.name)
        channels.kicks.write(time.monotonic(), count=channels.kicks.count)

    async def driver_stats(self, clear: bool = False) -> dict[str, Any]:
        """Driver-side figures: ``servo_sends`` (time.monotonic() of each servoL), overruns."""
        self._check_open()
        host = self._host
        if host is None:
            raise errors.DeviceClosedError("device is not open", device=self.name)
        stats: dict[str, Any] = await host.call("stats", clear)
        return stats
