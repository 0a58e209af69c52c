"""The pyrealsense2 side of a RealSense camera: one pipeline, owned by a driver process.

:class:`RealSenseDriver` runs in a :class:`hw.isolation.ProcessHost` child, because
``rs.pipeline.start()`` can block for ~15 s holding the GIL. It streams depth (z16) and colour
(rgb8), aligns depth to colour with ``rs.align``, converts depth to float32 metres with the
depth sensor's scale, maps the colour frame's hardware timestamp to the host clock, counts
dropped frame sets, and writes every frame set into a shared-memory :class:`hw.ring.RingBuffer`
that the parent reads (:mod:`hw.realsense.camera`). One byte per frame on a notification pipe
wakes the parent's reader without polling.

Where the frames come from is a :class:`Source`; every source goes through the same pipeline,
alignment, conversion and ring:

* :class:`DeviceSource`: a connected camera chosen by serial (``config.enable_device``);
* :class:`FileSource`: a recording (``config.enable_device_from_file``, no repeat), optionally
  played in real time;
* :class:`SoftwareSource`: an ``rs.software_device`` on a private context (tests, benchmarks).
"""

from __future__ import annotations

import abc
import importlib.metadata
import os
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyrealsense2 as rs
import structlog

from hw.errors import HalConfigError, HalConnectionError
from hw.realsense.timesync import ClockMapper, DropCounter
from hw.ring import FieldSpec, RingBuffer

if TYPE_CHECKING:
    from hw.realsense.softdev import SoftwareCamera

log = structlog.get_logger(__name__)

RING_CAPACITY = 4
NOTIFY_FRAME = b"\x01"  # a frame set was written to the ring
NOTIFY_ENDED = b"\x02"  # the source can produce no more frames (end of a recording)
_END_GRACE_S = 0.2  # an exhausted source is "ended" once no frame came for this long


def sdk_version() -> str:
    try:
        return importlib.metadata.version("pyrealsense2")
    except importlib.metadata.PackageNotFoundError:
        return str(getattr(rs, "__version__", "unknown"))


def ring_fields(width: int, height: int) -> FieldSpec:
    """Layout of one frame set in shared memory; the ring's own time is the receive time."""
    return {
        "color": ((height, width, 3), np.uint8),
        "depth": ((height, width), np.float32),
        "t_device": ((), np.float64),
        "t_host": ((), np.float64),
        "frame_number": ((), np.int64),
        "dropped": ((), np.int64),
    }


@dataclass(frozen=True, slots=True)
class DriverSpec:
    """Everything the driver process needs; picklable."""

    name: str
    serial: str
    playback: str | None
    playback_real_time: bool
    width: int
    height: int
    depth_width: int
    depth_height: int
    fps: int
    auto_exposure_priority: bool
    shm_name: str
    ring_capacity: int = RING_CAPACITY
    notify: Connection | None = None  # write end: one byte per frame set written
    wait_ms: int = 5  # longest a cycle waits for frames (bounds the latency of calls)
    clock_window_s: float = 2.0


# --------------------------------------------------------------------------- sources


def _info(dev: Any, key: Any) -> str:
    try:
        return str(dev.get_info(key)) if dev.supports(key) else ""
    except RuntimeError:
        return ""


def _describe_devices(ctx: Any) -> list[str]:
    out = []
    for dev in ctx.query_devices():
        serial = _info(dev, rs.camera_info.serial_number) or "?"
        out.append(f"{serial} ({_info(dev, rs.camera_info.name) or 'unknown model'})")
    return out


class Source(abc.ABC):
    """Where a pipeline's frames come from."""

    label: str = ""

    @abc.abstractmethod
    def context(self) -> Any:
        """The ``rs.context`` the pipeline runs on."""

    @abc.abstractmethod
    def configure(self, config: Any) -> None:
        """Pick the device on an ``rs.config`` (streams are enabled by the driver)."""

    def listing_device(self) -> Any:
        """A device whose stream profiles explain an unsupported configuration (or None)."""
        return None

    def started(self, profile: Any) -> None:
        """Called once the pipeline streams."""
        return None

    def pump(self) -> None:
        """Called every cycle before waiting for frames."""
        return None

    def ended(self) -> bool:
        """True once no more frames can come (end of a recording)."""
        return False

    def close(self) -> None:
        """Called after the pipeline stopped."""
        return None


class DeviceSource(Source):
    """A connected camera, chosen by serial number."""

    def __init__(self, serial: str, name: str) -> None:
        self.serial = serial
        self.label = f"RealSense {serial}"
        self._name = name
        self._ctx: Any = None
        self._dev: Any = None

    def context(self) -> Any:
        ctx = rs.context()
        devices = list(ctx.query_devices())
        for dev in devices:
            if _info(dev, rs.camera_info.serial_number) == self.serial:
                self._dev = dev
                break
        else:
            connected = ", ".join(_describe_devices(ctx)) or "none"
            raise HalConnectionError(
                f"no RealSense camera with serial {self.serial} is connected (connected: {connected}); "
                "check the cable (USB3), the serial in config and the udev rules",
                device=self._name,
            )
        self._ctx = ctx
        return ctx

    def configure(self, config: Any) -> None:
        config.enable_device(self.serial)

    def listing_device(self) -> Any:
        return self._dev


class FileSource(Source):
    """A recording, played once (no repeat)."""

    def __init__(self, path: Path, real_time: bool, name: str) -> None:
        self.path = path
        self.real_time = real_time
        self.label = f"RealSense playback {path}"
        self._name = name
        self._playback: Any = None

    def context(self) -> Any:
        if not self.path.is_file():
            raise HalConfigError(f"playback file {self.path} does not exist", device=self._name)
        return rs.context()

    def configure(self, config: Any) -> None:
        config.enable_device_from_file(str(self.path), repeat_playback=False)

    def listing_device(self) -> Any:
        return rs.context().load_device(str(self.path))

    def started(self, profile: Any) -> None:
        self._playback = profile.get_device().as_playback()
        self._playback.set_real_time(self.real_time)

    def ended(self) -> bool:
        return self._playback is not None and self._playback.current_status() == rs.playback_status.stopped


class SoftwareSource(Source):
    """An ``rs.software_device`` streamed live on a context of its own.

    SDK 2.54's device hub cannot match a software device by serial (``enable_device`` answers
    "No device connected"), so the pipeline takes the context's only device."""

    def __init__(self, camera: SoftwareCamera) -> None:
        self.camera = camera
        self.label = f"software device {camera.scene.serial}"

    def context(self) -> Any:
        ctx = rs.context()
        self.camera.device.add_to(ctx)
        return ctx

    def configure(self, config: Any) -> None:
        return None

    def listing_device(self) -> Any:
        return self.camera.device

    def pump(self) -> None:
        self.camera.pump()

    def ended(self) -> bool:
        n = self.camera.scene.n_frames
        return bool(n) and self.camera.produced >= n


def _profiles_text(dev: Any) -> str:
    if dev is None:
        return "unknown"
    seen: dict[str, set[str]] = {"depth z16": set(), "color rgb8": set()}
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            if not p.is_video_stream_profile():
                continue
            vp = p.as_video_stream_profile()
            key = None
            if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16:
                key = "depth z16"
            elif p.stream_type() == rs.stream.color and p.format() == rs.format.rgb8:
                key = "color rgb8"
            if key is not None:
                seen[key].add(f"{vp.width()}x{vp.height()}@{p.fps()}")
    return "; ".join(f"{k}: {', '.join(sorted(v)) or 'none'}" for k, v in seen.items())


# --------------------------------------------------------------------------- driver


class RealSenseDriver:
    """One pipeline streaming aligned RGB-D frame sets into a shared ring (driver process)."""

    def __init__(self, spec: DriverSpec, source: Source) -> None:
        self.spec = spec
        self.source = source
        self._ring = RingBuffer(
            ring_fields(spec.width, spec.height), spec.ring_capacity, shm_name=spec.shm_name, create=False
        )
        self._notify_fd: int | None = None
        if spec.notify is not None:
            self._notify_fd = spec.notify.fileno()
            os.set_blocking(self._notify_fd, False)
        self._pipe: Any = None
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        spec, src = self.spec, self.source
        ctx = src.context()
        pipe = rs.pipeline(ctx)
        config = rs.config()
        src.configure(config)
        config.enable_stream(rs.stream.depth, spec.depth_width, spec.depth_height, rs.format.z16, spec.fps)
        config.enable_stream(rs.stream.color, spec.width, spec.height, rs.format.rgb8, spec.fps)
        if not config.can_resolve(rs.pipeline_wrapper(pipe)):
            raise HalConfigError(
                f"{src.label} cannot stream depth z16 {spec.depth_width}x{spec.depth_height} and colour rgb8 "
                f"{spec.width}x{spec.height} at {spec.fps} fps; it offers {_profiles_text(src.listing_device())}",
                device=spec.name,
            )
        profile = pipe.start(config)
        self._pipe = pipe
        src.started(profile)
        dev = profile.get_device()
        self.device_info = {
            "model": _info(dev, rs.camera_info.name),
            "serial": _info(dev, rs.camera_info.serial_number),
            "firmware": _info(dev, rs.camera_info.firmware_version),
            "recommended_firmware": _info(dev, rs.camera_info.recommended_firmware_version),
            "product_line": _info(dev, rs.camera_info.product_line),
            "usb": _info(dev, rs.camera_info.usb_type_descriptor),
        }
        if spec.serial and self.device_info["serial"] and self.device_info["serial"] != spec.serial:
            log.warning(
                "realsense.serial_mismatch", device=spec.name, configured=spec.serial, found=self.device_info["serial"]
            )
        self.depth_scale = float(dev.first_depth_sensor().get_depth_scale())
        if self.depth_scale <= 0:
            raise HalConnectionError(f"{src.label} reports a depth scale of {self.depth_scale}", device=spec.name)
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        intr = color.get_intrinsics()
        self.intrinsics = {
            "width": int(intr.width),
            "height": int(intr.height),
            "fx": float(intr.fx),
            "fy": float(intr.fy),
            "cx": float(intr.ppx),
            "cy": float(intr.ppy),
            "model": str(intr.model).rsplit(".", 1)[-1],
            "coeffs": [float(c) for c in intr.coeffs],
        }
        self.fps = int(color.fps())
        self.auto_exposure_priority = self._set_auto_exposure_priority(dev)
        self._align = rs.align(rs.stream.color)
        self._depth_m = np.zeros((spec.height, spec.width), dtype=np.float32)
        self._clock = ClockMapper(window_s=spec.clock_window_s)
        self._drops = DropCounter()
        self.frames = 0
        self.incomplete = 0
        self.errors = 0
        self.last_error = ""
        self.timestamp_domain = ""
        self._ended = False
        self._last_frame_t = time.monotonic()
        self._work_s: deque[float] = deque(maxlen=512)  # receive -> ring written and reader woken
        log.info("realsense.started", device=spec.name, source=src.label, **self.device_info)

    def _set_auto_exposure_priority(self, dev: Any) -> bool | None:
        """Set the option on the sensor that streams colour (on a D405 that is the stereo module)."""
        want = 1.0 if self.spec.auto_exposure_priority else 0.0
        for sensor in dev.query_sensors():
            if not any(p.stream_type() == rs.stream.color for p in sensor.get_stream_profiles()):
                continue
            if not sensor.supports(rs.option.auto_exposure_priority):
                log.info("realsense.no_auto_exposure_priority", device=self.spec.name)
                return None
            if not sensor.is_option_read_only(rs.option.auto_exposure_priority):
                sensor.set_option(rs.option.auto_exposure_priority, want)
            return bool(sensor.get_option(rs.option.auto_exposure_priority))
        return None

    # ------------------------------------------------------------------ calls from the parent
    def describe(self) -> dict[str, Any]:
        return {
            "info": dict(self.device_info),
            "intrinsics": dict(self.intrinsics),
            "depth_scale": self.depth_scale,
            "fps": self.fps,
            "sdk": sdk_version(),
            "auto_exposure_priority": self.auto_exposure_priority,
            "source": self.source.label,
        }

    def status(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "dropped": self._drops.dropped,
            "incomplete": self.incomplete,
            "errors": self.errors,
            "last_error": self.last_error,
            "ended": self._ended or self.source.ended(),
            "timestamp_domain": self.timestamp_domain,
            "clock_offset": self._clock.offset,
            "clock_resets": self._clock.resets,
            "work_ms_p50": self._work_percentile(50),
            "work_ms_p99": self._work_percentile(99),
        }

    def _work_percentile(self, q: float) -> float | None:
        return float(np.percentile(np.asarray(self._work_s), q) * 1000.0) if self._work_s else None

    # ------------------------------------------------------------------ frame pump
    def cycle(self) -> None:
        try:
            self.source.pump()
            ok, frames = self._pipe.try_wait_for_frames(self.spec.wait_ms)
            now = time.monotonic()
            if ok:
                self._deliver(frames, now)
                self._last_frame_t = now
            elif not self._ended and now - self._last_frame_t > _END_GRACE_S and self.source.ended():
                # the source is exhausted and the pipeline has had time to deliver what it held
                self._ended = True
                log.info("realsense.stream_ended", device=self.spec.name, frames=self.frames)
                self._notify(NOTIFY_ENDED)
        except RuntimeError as exc:  # the SDK's error for a lost device, a bad frame ...
            self.errors += 1
            if str(exc) != self.last_error:
                log.error("realsense.cycle_error", device=self.spec.name, error=str(exc))
            self.last_error = str(exc)

    def _deliver(self, frames: Any, t_receive: float) -> None:
        color = frames.get_color_frame()
        depth = frames.get_depth_frame()
        if not color or not depth:
            self.incomplete += 1
            return
        self._drops.update({"color": int(color.get_frame_number()), "depth": int(depth.get_frame_number())})
        if not self.timestamp_domain:
            self._note_domain(color)
        mapped = self._clock.update(float(color.get_timestamp()) / 1000.0, t_receive)
        aligned = self._align.process(frames)
        raw = np.asanyarray(aligned.get_depth_frame().get_data())
        np.multiply(raw, np.float32(self.depth_scale), out=self._depth_m, casting="unsafe")
        image = np.asanyarray(aligned.get_color_frame().get_data())
        self._ring.write(
            t_receive,
            color=image,
            depth=self._depth_m,
            t_device=mapped.t_device,
            t_host=mapped.t_host,
            frame_number=int(color.get_frame_number()),
            dropped=self._drops.dropped,
        )
        self.frames += 1
        self._notify(NOTIFY_FRAME)
        self._work_s.append(time.monotonic() - t_receive)

    def _notify(self, what: bytes) -> None:
        if self._notify_fd is None:
            return
        try:
            os.write(self._notify_fd, what)
        except (BlockingIOError, BrokenPipeError):
            pass  # the reader is behind (it reads the ring anyway) or gone

    def _note_domain(self, frame: Any) -> None:
        domain = frame.get_frame_timestamp_domain()
        self.timestamp_domain = str(domain).rsplit(".", 1)[-1]
        if domain == rs.timestamp_domain.system_time:
            log.warning(
                "realsense.host_timestamps",
                device=self.spec.name,
                detail="frame metadata unavailable: timestamps are host arrival times, not hardware clock",
            )

    def close(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as exc:
                log.warning("realsense.stop_failed", device=self.spec.name, error=str(exc))
        self.source.close()
        self._ring.close()
        if self.spec.notify is not None:
            self.spec.notify.close()


def realsense_driver(spec: DriverSpec) -> RealSenseDriver:
    """Default driver factory: a recording when ``spec.playback`` is set, else the camera by serial."""
    if spec.playback is not None:
        source: Source = FileSource(Path(spec.playback), spec.playback_real_time, spec.name)
    else:
        source = DeviceSource(spec.serial, spec.name)
    return RealSenseDriver(spec, source)
