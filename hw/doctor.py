"""Device checks behind ``vista-rt doctor``: is each configured device there and healthy?

:func:`check_devices` builds every configured device through :mod:`hw.registry`, opens each one
with a bounded timeout (all devices at once, so the slowest bounds the run), reads a few samples,
closes it, and returns one :class:`DeviceCheck` per device: reachable or not, model, serial,
versions (firmware, SDK), the rate it measured against the rate expected, the arm's safety state,
a status (ok / warn / fail) and a one-line detail saying why. Nothing here prints; the CLI turns
the list into a table (:func:`format_table` is a plain-text rendering it may use).
"""

from __future__ import annotations

import asyncio
import enum
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import structlog

from hw.config import HalConfig
from hw.errors import HalError
from hw.interfaces import Arm, Camera, Device, Gripper
from hw.registry import BuildContext, Clock, load_backend
from hw.types import DeviceInfo, GripperFault, RobotMode, SafetyMode

log = structlog.get_logger(__name__)

_OPEN_MARGIN_S = 5.0  # on top of a backend's own start/connect timeout
_DEFAULT_OPEN_S = 15.0  # backends without a start timeout of their own (sim: model compile, GL)
_CLOSE_S = 5.0
_RATE_WARN = 0.8  # measured below this fraction of the expected rate: warn
_POLL_WINDOW_S = 0.3  # arm / gripper: how long state is polled to measure its update rate


class CheckStatus(enum.Enum):
    OK = "ok"
    WARN = "warn"
    FAIL = "fail"

    @property
    def rank(self) -> int:
        return {"ok": 0, "warn": 1, "fail": 2}[self.value]


def worst(statuses: Sequence[CheckStatus]) -> CheckStatus:
    return max(statuses, key=lambda s: s.rank, default=CheckStatus.OK)


@dataclass(frozen=True, slots=True)
class DeviceCheck:
    """One row of ``vista-rt doctor``."""

    role: str  # "arm", "gripper", "cameras.global", "cameras.wrist"
    kind: str  # "arm" | "gripper" | "camera"
    backend: str
    status: CheckStatus
    detail: str  # one line: what was measured, or what went wrong and what to do
    reachable: bool = False
    model: str = ""
    serial: str = ""
    versions: str = ""  # e.g. "firmware 1.2.3; sdk 2.54.2.5684"
    rate_hz: float | None = None  # measured
    expected_hz: float | None = None
    safety: str = ""  # arm: safety mode, robot mode, program running
    open_s: float | None = None


def _configured(cfg: HalConfig) -> list[tuple[str, str, str, Any]]:
    """(role, kind, device name, backend config) of every configured device."""
    out: list[tuple[str, str, str, Any]] = [
        ("arm", "arm", "arm", cfg.arm),
        ("gripper", "gripper", "gripper", cfg.gripper),
        ("cameras.global", "camera", "global", cfg.cameras.global_),
    ]
    if cfg.cameras.wrist is not None:
        out.append(("cameras.wrist", "camera", "wrist", cfg.cameras.wrist))
    return out


def _open_timeout(dev_cfg: Any) -> float:
    own = getattr(dev_cfg, "start_timeout_s", None) or getattr(dev_cfg, "connect_timeout_s", None)
    return float(own) + _OPEN_MARGIN_S if own else _DEFAULT_OPEN_S


def _versions(info: DeviceInfo) -> str:
    parts = [f"firmware {info.firmware}"] if info.firmware else []
    for key in ("sdk", "polyscope", "protocol"):
        if info.extra.get(key):
            parts.append(f"{key} {info.extra[key]}")
    return "; ".join(parts)


def _expected_rate(dev: Device, info: DeviceInfo) -> float | None:
    if isinstance(dev, Camera):
        return float(dev.rate_hz)
    for key in ("frequency_hz", "control_hz", "poll_hz"):
        raw = info.extra.get(key)
        if raw:
            try:
                value = float(raw)
            except ValueError:
                continue
            if value > 0:
                return value
    return None


def _rate(times: Sequence[float]) -> float | None:
    distinct = sorted(set(times))
    if len(distinct) < 2 or distinct[-1] <= distinct[0]:
        return None
    return (len(distinct) - 1) / (distinct[-1] - distinct[0])


# --------------------------------------------------------------------------- probes


@dataclass(slots=True)
class _Probe:
    status: CheckStatus
    notes: list[str]
    rate_hz: float | None = None
    safety: str = ""


async def _probe_camera(cam: Camera, samples: int) -> _Probe:
    notes: list[str] = []
    status = CheckStatus.OK
    timeout = max(1.0, 3.0 / max(cam.rate_hz, 1e-3))
    frames = []
    try:
        for _ in range(samples):
            frames.append(await cam.read(timeout))
    except HalError as exc:
        status = CheckStatus.FAIL
        notes.append(f"read failed after {len(frames)} frames: {exc}")
    rate = _rate([f.t_host for f in frames])
    if frames:
        last = frames[-1]
        h, w = last.depth.shape
        valid = float(np.count_nonzero(last.depth > 0)) / max(1, last.depth.size)
        notes.append(f"{len(frames)} frames {w}x{h}, depth valid {valid:.0%}")
        if valid < 0.05:
            status = worst([status, CheckStatus.WARN])
            notes.append("almost no valid depth (lens covered, too close, or emitter off)")
    dropped = cam.dropped_frames
    if dropped:
        status = worst([status, CheckStatus.WARN])
        notes.append(f"{dropped} frames dropped")
    ext = cam.extrinsics
    if np.array_equal(ext.matrix, np.eye(4)):
        status = worst([status, CheckStatus.WARN])
        notes.append(f"extrinsics are identity in {ext.parent} (not calibrated)")
    return _Probe(status, notes, rate)


async def _poll(read: Callable[[], Any], stamp: Callable[[Any], float], window_s: float) -> tuple[list[Any], Any]:
    states: list[Any] = []
    t_end = time.monotonic() + window_s
    while time.monotonic() < t_end:
        states.append(await read())
        await asyncio.sleep(0.002)
    return states, _rate([stamp(s) for s in states])


def _safety_text(mode: SafetyMode, robot: RobotMode, running: bool) -> str:
    return f"{mode.name.lower()}, robot {robot.name.lower()}, program {'running' if running else 'stopped'}"


async def _probe_arm(arm: Arm, window_s: float) -> _Probe:
    states, rate = await _poll(arm.read_state, lambda s: float(s.t_controller), window_s)
    last = states[-1]
    safety = _safety_text(SafetyMode(last.safety_mode), RobotMode(last.robot_mode), bool(last.program_running))
    notes = [f"{len(states)} states"]
    status = CheckStatus.OK
    if rate is None:
        status = CheckStatus.FAIL
        notes.append("controller timestamp is not advancing (stale state)")
    if not SafetyMode(last.safety_mode).allows_motion:
        status = CheckStatus.FAIL
        notes.append(f"safety mode {SafetyMode(last.safety_mode).name} forbids motion (operator action needed)")
    elif not last.program_running or RobotMode(last.robot_mode) != RobotMode.RUNNING:
        status = worst([status, CheckStatus.WARN])
        notes.append("arm not running a program (power on, release brakes, remote control mode)")
    if not last.connected:
        status = worst([status, CheckStatus.WARN])
        notes.append("arm reports disconnected")
    return _Probe(status, notes, rate, safety)


async def _probe_gripper(gripper: Gripper, window_s: float) -> _Probe:
    states, rate = await _poll(gripper.read_state, lambda s: float(s.t_device), window_s)
    last = states[-1]
    lo, hi = gripper.width_range
    notes = [f"{len(states)} states, width {last.width * 1000:.1f} mm"]
    status = CheckStatus.OK
    if last.fault != GripperFault.NONE:
        status = CheckStatus.FAIL
        detail = f": {last.fault_detail}" if last.fault_detail else ""
        notes.append(f"fault {last.fault.name}{detail}")
    if not (lo - 0.002 <= last.width <= hi + 0.002):
        status = worst([status, CheckStatus.WARN])
        notes.append(f"width outside the configured range [{lo * 1000:.1f}, {hi * 1000:.1f}] mm (check calibration)")
    if rate is None:
        status = worst([status, CheckStatus.WARN])
        notes.append("state timestamp is not advancing")
    return _Probe(status, notes, rate)


# --------------------------------------------------------------------------- one device


async def _check_one(
    role: str, kind: str, dev: Device, dev_cfg: Any, samples: int, open_timeout: float | None
) -> DeviceCheck:
    backend = str(dev_cfg.backend)
    limit = open_timeout if open_timeout is not None else _open_timeout(dev_cfg)
    base = DeviceCheck(role=role, kind=kind, backend=backend, status=CheckStatus.FAIL, detail="")
    t0 = time.monotonic()
    try:
        try:
            async with asyncio.timeout(limit):
                await dev.open()
        except TimeoutError:
            return replace(base, detail=f"open did not finish within {limit:.1f} s")
        except (HalError, OSError) as exc:
            return replace(base, detail=f"unreachable: {exc}")
        open_s = time.monotonic() - t0
        info = dev.info()
        if isinstance(dev, Camera):
            probe = await _probe_camera(dev, samples)
        elif isinstance(dev, Arm):
            probe = await _probe_arm(dev, _POLL_WINDOW_S)
        elif isinstance(dev, Gripper):
            probe = await _probe_gripper(dev, _POLL_WINDOW_S)
        else:
            probe = _Probe(CheckStatus.WARN, ["no probe for this device kind"])
        info = dev.info()  # some backends learn model and firmware while streaming
        expected = _expected_rate(dev, info)
        status, notes = probe.status, list(probe.notes)
        if probe.rate_hz is not None and expected is not None:
            notes.insert(0, f"{probe.rate_hz:.1f} Hz (expected {expected:g})")
            if probe.rate_hz < _RATE_WARN * expected:
                status = worst([status, CheckStatus.WARN])
        elif probe.rate_hz is not None:
            notes.insert(0, f"{probe.rate_hz:.1f} Hz")
        notes.insert(0, f"open {open_s:.2f} s")
        return replace(
            base,
            status=status,
            detail="; ".join(notes),
            reachable=True,
            model=info.model,
            serial=info.serial,
            versions=_versions(info),
            rate_hz=probe.rate_hz,
            expected_hz=expected,
            safety=probe.safety,
            open_s=open_s,
        )
    except (HalError, OSError, RuntimeError) as exc:
        return replace(base, status=CheckStatus.FAIL, detail=f"check failed: {exc}", reachable=dev.is_open)
    finally:
        try:
            async with asyncio.timeout(_CLOSE_S):
                await dev.close()
        except (TimeoutError, HalError) as exc:
            log.warning("doctor.close_failed", device=role, error=str(exc) or type(exc).__name__)


async def check_devices(
    hal_cfg: HalConfig,
    clock: Clock,
    *,
    samples: int = 10,
    open_timeout: float | None = None,
) -> list[DeviceCheck]:
    """Check every configured device; one :class:`DeviceCheck` per device, in config order.

    ``open_timeout`` overrides each backend's own bound (its start/connect timeout + 5 s).
    Devices are built through the registry with one shared :class:`BuildContext` (the sim
    devices share one world) in real-time mode, opened and probed concurrently, and closed."""
    if samples < 2:
        raise ValueError(f"doctor needs at least 2 samples per camera to measure a rate, got {samples}")
    ctx = BuildContext(config=hal_cfg, clock=clock, lockstep=False)
    rows: list[DeviceCheck | None] = []
    jobs: list[tuple[int, str, str, Device, Any]] = []
    for role, kind, name, dev_cfg in _configured(hal_cfg):
        try:
            cls = load_backend(kind, dev_cfg.backend)
            dev = cls.from_config(name, dev_cfg, ctx)
        except (HalError, ValueError, OSError) as exc:
            rows.append(
                DeviceCheck(
                    role=role,
                    kind=kind,
                    backend=str(dev_cfg.backend),
                    status=CheckStatus.FAIL,
                    detail=f"cannot build: {exc}",
                )
            )
            continue
        if not isinstance(dev, Device):
            rows.append(
                DeviceCheck(
                    role=role,
                    kind=kind,
                    backend=str(dev_cfg.backend),
                    status=CheckStatus.FAIL,
                    detail=f"backend built a {type(dev).__name__}, not a device",
                )
            )
            continue
        jobs.append((len(rows), role, kind, dev, dev_cfg))
        rows.append(None)
    results = await asyncio.gather(
        *(_check_one(role, kind, dev, dev_cfg, samples, open_timeout) for _, role, kind, dev, dev_cfg in jobs)
    )
    for (index, *_), result in zip(jobs, results, strict=True):
        rows[index] = result
    out = [r for r in rows if r is not None]
    for r in out:
        log.info("doctor.check", device=r.role, status=r.status.value, detail=r.detail)
    return out


def format_table(checks: Sequence[DeviceCheck]) -> str:
    """Plain-text table of checks (one line per device; long details are kept whole)."""
    header = ("device", "status", "backend", "model", "serial", "versions", "rate", "safety", "detail")
    rows = []
    for c in checks:
        if c.rate_hz is not None and c.expected_hz is not None:
            rate = f"{c.rate_hz:.1f}/{c.expected_hz:g} Hz"
        elif c.rate_hz is not None:
            rate = f"{c.rate_hz:.1f} Hz"
        else:
            rate = "-"
        rows.append(
            (
                c.role,
                c.status.value.upper(),
                c.backend,
                c.model or "-",
                c.serial or "-",
                c.versions or "-",
                rate,
                c.safety or "-",
                c.detail,
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    widths[-1] = 0  # the detail column is not padded
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip()]
    for r in rows:
        lines.append("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    return "\n".join(lines)


__all__ = ["CheckStatus", "DeviceCheck", "check_devices", "format_table", "worst"]
