"""Latency calibration: the file the runtime time-aligns with, and the estimators that fill it.

Every device delivers data that is older than its timestamp says, and acts later than it is
told. ``tools/calibrate_latency.py`` measures those offsets (commanded against measured, as
UMI does with its per-sensor latency constants) and writes a :class:`LatencyCalibration`;
the runtime loads it with :func:`load_latency` and applies it with pure functions:

* ``cameras[role]``: **capture offset**. A frame stamped ``t_host`` was exposed at
  ``t_host - cameras[role].latency_s`` (:meth:`LatencyCalibration.correct_capture_time`).
* ``arm_state`` / ``gripper_state``: **state offset**. A state stamped ``t_host`` describes the
  device at ``t_host - latency_s`` (:meth:`LatencyCalibration.correct_state_time`).
* ``arm_command`` / ``gripper_command``: **command latency**. Motion starts ``latency_s`` after
  the time a command asks for (the waypoint time for the arm; the send time for the gripper),
  so commands must be stamped or sent that much earlier (:meth:`LatencyCalibration.command_lead`).

All values are seconds on the runtime clock. A missing entry means "not measured" and applies
as 0. Each entry keeps its provenance (backend, serial, method, samples, p50/p99/spread), and
the file keeps the date and the configuration it was measured with.

The estimators at the end (:func:`fit_ramp`, :func:`envelope_offset`, :func:`summarize`) are
pure numpy functions used by the calibration tool; they live here so that they are typed and
unit-tested with the model they feed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import Field, ValidationError, field_validator

from hw.config import HalConfig, StrictModel

FORMAT_VERSION: Literal[1] = 1
MAX_ABS_LATENCY_S = 5.0  # anything larger is a measurement or unit error, not a latency
_CAMERA_ROLES = ("global", "wrist")

Seconds = Annotated[float, Field(ge=-MAX_ABS_LATENCY_S, le=MAX_ABS_LATENCY_S, allow_inf_nan=False)]
NonNegSeconds = Annotated[float, Field(ge=0.0, le=MAX_ABS_LATENCY_S, allow_inf_nan=False)]
StateDevice = Literal["arm", "gripper"]
CommandDevice = Literal["arm", "gripper"]
FloatArray = npt.NDArray[np.float64]


class LatencyError(ValueError):
    """A latency calibration file that cannot be used; ``str()`` is one line."""


class Estimate(StrictModel):
    """One measured latency and where it came from."""

    latency_s: Seconds  # the value the runtime applies (the median of the measurements)
    p50_s: Seconds
    p99_s: Seconds
    spread_s: NonNegSeconds  # p99 - p1 of the measurements
    samples: Annotated[int, Field(ge=1)]  # states/frames for offsets, trials for command latencies
    method: str
    backend: str  # hal backend of the device ("sim", "ur3", "dynamixel", "realsense", ...)
    serial: str = ""

    @classmethod
    def from_values(
        cls, values: Sequence[float] | FloatArray, *, method: str, backend: str, serial: str = ""
    ) -> Estimate:
        """Summarise measurements (seconds); raises ValueError when there are none."""
        s = summarize(values)
        return cls(
            latency_s=s["p50"],
            p50_s=s["p50"],
            p99_s=s["p99"],
            spread_s=s["spread"],
            samples=int(s["n"]),
            method=method,
            backend=backend,
            serial=serial,
        )


class LatencyCalibration(StrictModel):
    """The latency calibration file (YAML). Missing entries apply as 0 s."""

    version: Literal[1] = FORMAT_VERSION
    created: datetime = Field(default_factory=lambda: datetime.now(UTC))
    tool: str = "tools/calibrate_latency.py"
    config: str = ""  # the configuration source it was measured with
    time_mode: Literal["lockstep", "realtime"] = "realtime"
    cameras: dict[str, Estimate] = Field(default_factory=dict)  # role -> capture offset
    arm_state: Estimate | None = None
    arm_command: Estimate | None = None
    gripper_state: Estimate | None = None
    gripper_command: Estimate | None = None
    notes: tuple[str, ...] = ()

    @field_validator("cameras")
    @classmethod
    def _roles(cls, v: dict[str, Estimate]) -> dict[str, Estimate]:
        bad = sorted(set(v) - set(_CAMERA_ROLES))
        if bad:
            raise ValueError(f"unknown camera role {bad[0]!r} (expected one of: {', '.join(_CAMERA_ROLES)})")
        return v

    @field_validator("created")
    @classmethod
    def _aware(cls, v: datetime) -> datetime:
        return v if v.tzinfo is not None else v.replace(tzinfo=UTC)

    # ------------------------------------------------------------------ what the runtime applies
    def capture_offset(self, role: str) -> float:
        est = self.cameras.get(role)
        return est.latency_s if est is not None else 0.0

    def correct_capture_time(self, role: str, t_host: float) -> float:
        """When the frame a camera stamped ``t_host`` was really exposed."""
        return t_host - self.capture_offset(role)

    def state_offset(self, device: StateDevice) -> float:
        est = self.arm_state if device == "arm" else self.gripper_state
        return est.latency_s if est is not None else 0.0

    def correct_state_time(self, device: StateDevice, t_host: float) -> float:
        """When the device really was in the state it reported at ``t_host``."""
        return t_host - self.state_offset(device)

    def command_lead(self, device: CommandDevice = "arm") -> float:
        """How far ahead of the time an action is due it must be stamped (arm waypoints) or sent
        (gripper moves) so that the motion happens on time; never negative."""
        est = self.arm_command if device == "arm" else self.gripper_command
        return max(0.0, est.latency_s) if est is not None else 0.0

    def entries(self) -> dict[str, Estimate]:
        """Every measured entry by name (``camera.<role>``, ``arm_state``, ...), in table order."""
        out = {f"camera.{role}": est for role, est in sorted(self.cameras.items())}
        for name in ("arm_state", "arm_command", "gripper_state", "gripper_command"):
            est = getattr(self, name)
            if est is not None:
                out[name] = est
        return out

    def mismatches(self, hal: HalConfig) -> list[str]:
        """Where this file was measured on other devices than ``hal`` configures (one line each).

        The runtime should warn (or refuse, on hardware) when this is not empty."""
        backends = hal.backends()
        devices: dict[str, tuple[str, str]] = {
            "arm_state": ("arm", ""),
            "arm_command": ("arm", ""),
            "gripper_state": ("gripper", ""),
            "gripper_command": ("gripper", ""),
        }
        cams = {"global": hal.cameras.global_, "wrist": hal.cameras.wrist}
        for role, cam in cams.items():
            if cam is not None:
                devices[f"camera.{role}"] = (f"cameras.{role}", cam.serial)
        out: list[str] = []
        for name, est in self.entries().items():
            if name not in devices:
                out.append(f"{name}: measured, but that camera is not configured")
                continue
            slot, serial = devices[name]
            if est.backend != backends[slot]:
                out.append(f"{name}: measured on backend {est.backend!r}, configured {backends[slot]!r}")
            elif serial and est.serial and serial != est.serial:
                out.append(f"{name}: measured on serial {est.serial!r}, configured {serial!r}")
        return out


NO_CALIBRATION = LatencyCalibration(created=datetime(1970, 1, 1, tzinfo=UTC), notes=("no calibration: all 0",))


# --------------------------------------------------------------------------- file I/O


def load_latency(path: Path) -> LatencyCalibration:
    """Read and validate a calibration file; :class:`LatencyError` (one line) when unusable."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LatencyError(
            f"latency file {path}: not found (measure one with tools/calibrate_latency.py --out {path})"
        ) from None
    except IsADirectoryError:
        raise LatencyError(f"latency file {path}: is a directory (expected a YAML file)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LatencyError(f"latency file {path}: cannot be read ({' '.join(str(exc).split())})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise LatencyError(f"latency file {where}: invalid YAML ({exc.problem or 'syntax error'})") from None
    except yaml.YAMLError as exc:
        raise LatencyError(f"latency file {path}: invalid YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict):
        got = "an empty file" if data is None else f"a {type(data).__name__}"
        raise LatencyError(f"latency file {path}: expected a mapping written by tools/calibrate_latency.py, got {got}")
    if "version" in data and data["version"] != FORMAT_VERSION:
        raise LatencyError(
            f"latency file {path}: version {data['version']!r} is not supported (expected {FORMAT_VERSION}); "
            "measure it again with tools/calibrate_latency.py"
        )
    try:
        return LatencyCalibration.model_validate(data)
    except ValidationError as exc:
        raise LatencyError(f"latency file {path}: {_first_error(exc)}") from None


def _first_error(exc: ValidationError) -> str:
    errors = exc.errors(include_url=False)
    err = errors[0]
    loc = ".".join(str(p) for p in err.get("loc", ())) or "(top level)"
    kind = err.get("type", "")
    if kind == "missing":
        what = "missing (a value is required)"
    elif kind == "extra_forbidden":
        what = "unknown key"
    else:
        msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
        what = f"got {_show(err.get('input'))} ({msg[:1].lower() + msg[1:]})"
    more = f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{loc}: {what}{more}"


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def dump_latency(cal: LatencyCalibration) -> str:
    """YAML text that :func:`load_latency` reads back to an equal value."""
    data = cal.model_dump(mode="json", exclude_none=True)
    text: str = yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=100)
    return text


def save_latency(path: Path, cal: LatencyCalibration) -> None:
    """Write the file atomically (a temporary file renamed over it); :class:`LatencyError` on failure."""
    path = Path(path)
    header = (
        "# vista-rt latency calibration (seconds). Written by tools/calibrate_latency.py;\n"
        "# the runtime subtracts cameras/*_state offsets from timestamps and leads commands by *_command.\n"
    )
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(header + dump_latency(cal), encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise LatencyError(f"latency file {path}: cannot be written ({exc.strerror or exc})") from None


# --------------------------------------------------------------------------- estimators


def summarize(values: Sequence[float] | FloatArray) -> dict[str, float]:
    """``p50``, ``p99``, ``spread`` (p99 - p1) and ``n`` of finite values (seconds)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("no finite measurements to summarise")
    p1, p50, p99 = (float(x) for x in np.percentile(v, [1.0, 50.0, 99.0]))
    return {"p50": p50, "p99": p99, "spread": max(0.0, p99 - p1), "n": float(v.size)}


@dataclass(frozen=True, slots=True)
class RampFit:
    """The onset of a ramp, or why none was found."""

    onset: float | None
    reason: str = ""


def ramp_onset(
    t: Sequence[float] | FloatArray,
    y: Sequence[float] | FloatArray,
    t_command: float,
    *,
    min_excursion: float,
    window: tuple[float, float] = (0.2, 0.8),
) -> float | None:
    """:func:`fit_ramp`'s onset (None when there is none)."""
    return fit_ramp(t, y, t_command, min_excursion=min_excursion, window=window).onset


def fit_ramp(
    t: Sequence[float] | FloatArray,
    y: Sequence[float] | FloatArray,
    t_command: float,
    *,
    min_excursion: float,
    window: tuple[float, float] = (0.2, 0.8),
) -> RampFit:
    """When a measured ramp started: fit a line to its rising part and intersect it with the
    level before the command.

    ``y`` is a signal that rests before ``t_command`` and then moves one way (a TCP
    displacement, a gripper width, an image displacement). The rest level is the median of the
    samples at or before ``t_command``; the excursion is the sample farthest from it after the
    command; the fit uses the first run of samples whose progress lies in ``window`` (fractions
    of the excursion), widened to (0.05, 0.95) when that holds fewer than two. There is no
    onset when there is no rest sample, the excursion is below ``min_excursion`` or hardly
    above the rest noise, or the fitted line does not move the way the excursion does.
    """
    tt = np.asarray(t, dtype=np.float64).reshape(-1)
    yy = np.asarray(y, dtype=np.float64).reshape(-1)
    if tt.shape != yy.shape:
        raise ValueError(f"ramp_onset: t and y differ in length ({tt.size} vs {yy.size})")
    ok = np.isfinite(tt) & np.isfinite(yy)
    tt, yy = tt[ok], yy[ok]
    order = np.argsort(tt, kind="stable")
    tt, yy = tt[order], yy[order]
    before = tt <= t_command
    if not before.any():
        return RampFit(None, "no sample before the command")
    rest = yy[before]
    base = float(np.median(rest))
    noise = float(np.median(np.abs(rest - base))) * 1.4826 if rest.size >= 3 else 0.0
    ta, ya = tt[~before], yy[~before]
    if ya.size < 2:
        return RampFit(None, f"{ya.size} samples after the command")
    k = int(np.argmax(np.abs(ya - base)))
    excursion = float(ya[k] - base)
    if abs(excursion) < max(min_excursion, 6.0 * noise):
        return RampFit(None, f"moved {abs(excursion):.3g} (needs {max(min_excursion, 6.0 * noise):.3g})")
    progress = (ya[: k + 1] - base) / excursion
    for lo, hi in (window, (0.05, 0.95)):
        idx = _first_run(progress, lo, hi)
        if idx.size >= 2:
            break
    else:
        return RampFit(None, "fewer than 2 samples on the ramp")
    slope, intercept = np.polyfit(ta[idx], ya[idx], 1)
    if slope == 0.0 or math.copysign(1.0, slope) != math.copysign(1.0, excursion):
        return RampFit(None, "the ramp does not move toward its excursion")
    return RampFit(float((base - intercept) / slope))


def _first_run(progress: FloatArray, lo: float, hi: float) -> npt.NDArray[np.intp]:
    """Indices of the samples in [lo, hi] between the first one at or above ``lo`` and the
    first one above ``hi`` after it."""
    above = np.nonzero(progress >= lo)[0]
    if above.size == 0:
        return np.zeros(0, dtype=np.intp)
    start = int(above[0])
    over = np.nonzero(progress[start:] > hi)[0]
    stop = start + int(over[0]) if over.size else progress.size
    seg = np.arange(start, stop)
    return seg[(progress[seg] >= lo) & (progress[seg] <= hi)]


def envelope_offset(
    t_device: Sequence[float] | FloatArray, t_host: Sequence[float] | FloatArray, window_s: float = 0.5
) -> tuple[float, float]:
    """``(a, b)`` of the lower envelope ``t_host - t_device ~= a + b * t_device``.

    For a device with its own clock, the least-delayed samples carry the clock offset plus only
    the (unobservable) minimum transport delay. Per ``window_s`` of device time the smallest
    offset is kept, a line through those minima follows drift, and the line is lowered until no
    sample lies below it. ``t_device + a + b * t_device`` then maps device time to host time.
    """
    td = np.asarray(t_device, dtype=np.float64).reshape(-1)
    th = np.asarray(t_host, dtype=np.float64).reshape(-1)
    if td.shape != th.shape or td.size == 0:
        raise ValueError(f"envelope_offset needs equal, non-empty sample lists, got {td.size} and {th.size}")
    if not window_s > 0:
        raise ValueError(f"envelope_offset window must be > 0 s, got {window_s}")
    off = th - td
    bins = np.floor((td - td.min()) / window_s).astype(np.int64)
    mins_t: list[float] = []
    mins_o: list[float] = []
    for b in np.unique(bins):
        sel = np.nonzero(bins == b)[0]
        j = sel[int(np.argmin(off[sel]))]
        mins_t.append(float(td[j]))
        mins_o.append(float(off[j]))
    if len(mins_t) >= 3 and max(mins_t) - min(mins_t) > 0:
        slope, a = (float(x) for x in np.polyfit(mins_t, mins_o, 1))
    else:
        slope, a = 0.0, float(min(mins_o))
    a -= max(0.0, float(np.max((a + slope * td) - off)))
    return a, slope


def table_rows(cal: LatencyCalibration) -> list[tuple[str, float, float, float, float, int, str]]:
    """Rows ``(entry, applied ms, p50 ms, p99 ms, spread ms, samples, method)`` for printing."""
    rows = []
    for name, est in cal.entries().items():
        rows.append(
            (
                name,
                round(est.latency_s * 1e3, 3),
                round(est.p50_s * 1e3, 3),
                round(est.p99_s * 1e3, 3),
                round(est.spread_s * 1e3, 3),
                est.samples,
                est.method,
            )
        )
    return rows
