"""RealSense L515 / D405 camera backend (``backend: realsense``).

The pyrealsense2 pipeline lives in a driver process (:mod:`hw.realsense.driver`) because
``rs.pipeline.start()`` can block for ~15 s holding the GIL. This side, on the event loop:

* ``open()`` creates the shared-memory ring, starts the driver process and waits for it to
  stream, bounded by ``start_timeout_s``: a driver that does not come up is killed and
  :class:`hw.errors.HalTimeoutError` names the camera's serial. A camera that is not connected
  gives :class:`hw.errors.HalConnectionError` listing the serials that are.
* ``read(timeout)`` returns the newest frame set newer than the last one returned: it sleeps on
  the driver's notification pipe (no polling) and copies the frame out of the ring;
  :class:`hw.errors.HalTimeoutError` after ``timeout``.
* ``playback: FILE`` replays a recording through the same driver, alignment and ring.

Extrinsics cannot come from the camera (it does not know how it is mounted): they come from
``extrinsics_file`` (see :func:`load_extrinsics`), else identity with a warning.
"""

from __future__ import annotations

import asyncio
import functools
import math
import multiprocessing as mp
import os
import time
import uuid
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import structlog
import yaml

from hw.config import RealSenseCameraConfig
from hw.errors import DeviceClosedError, HalConfigError, HalConnectionError, HalTimeoutError
from hw.interfaces import Camera
from hw.isolation import ProcessHost
from hw.realsense.driver import (
    NOTIFY_ENDED,
    RING_CAPACITY,
    DriverSpec,
    realsense_driver,
    ring_fields,
    sdk_version,
)
from hw.registry import BuildContext, Clock
from hw.ring import RingBuffer
from hw.types import DeviceFault, DeviceInfo, Extrinsics, FaultKind, Intrinsics, RGBDFrame

log = structlog.get_logger(__name__)

DriverFactory = Callable[[DriverSpec], Any]

_DEFAULT_PARENT = {"global": "base", "wrist": "gripper_root"}
_CYCLE_HZ = 1000.0  # the driver's cycle waits up to DriverSpec.wait_ms for frames itself


class _MonotonicClock:
    def now(self) -> float:
        return time.monotonic()


def default_parent(role: str) -> str:
    return _DEFAULT_PARENT.get(role, "base")


def load_extrinsics(path: Path | None, role: str) -> Extrinsics:
    """``T_parent_camera`` of the colour optical frame from a YAML/JSON file, else identity.

    The file holds ``parent`` (``base`` or ``gripper_root``) and ``matrix`` (4x4, rows; a rigid
    transform in metres)."""
    if path is None:
        parent = default_parent(role)
        log.warning(
            "realsense.extrinsics_identity",
            camera=role,
            parent=parent,
            detail="no extrinsics_file: identity pose assumed; calibrate the mount and set extrinsics_file",
        )
        return Extrinsics.identity(parent)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise HalConfigError(f"cannot read extrinsics_file {path}: {exc}", device=role) from exc
    if not isinstance(data, dict) or "matrix" not in data or "parent" not in data:
        raise HalConfigError(f"extrinsics_file {path} must hold 'parent' and 'matrix' (4x4)", device=role)
    parent = data["parent"]
    if parent not in ("base", "gripper_root"):
        raise HalConfigError(
            f"extrinsics_file {path}: parent must be 'base' or 'gripper_root', got {parent!r}", device=role
        )
    try:
        matrix = np.asarray(data["matrix"], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise HalConfigError(f"extrinsics_file {path}: matrix is not numeric: {exc}", device=role) from exc
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise HalConfigError(
            f"extrinsics_file {path}: matrix must be a finite 4x4, got shape {matrix.shape}", device=role
        )
    rot = matrix[:3, :3]
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise HalConfigError(f"extrinsics_file {path}: the last row must be [0, 0, 0, 1]", device=role)
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise HalConfigError(f"extrinsics_file {path}: the rotation block is not a proper rotation", device=role)
    return Extrinsics(parent=str(parent), matrix=matrix)


class RealSenseCamera(Camera):
    """A depth-aligned RGB-D RealSense camera (L515, D405, or a recording)."""

    def __init__(
        self,
        name: str,
        cfg: RealSenseCameraConfig,
        clock: Clock | None = None,
        *,
        extrinsics: Extrinsics | None = None,
        driver_factory: DriverFactory | None = None,
    ) -> None:
        super().__init__(name)
        self.cfg = cfg
        self._clock: Clock = clock if clock is not None else _MonotonicClock()
        self._extrinsics = extrinsics if extrinsics is not None else load_extrinsics(cfg.extrinsics_file, name)
        self._factory: DriverFactory = driver_factory if driver_factory is not None else realsense_driver
        self._label = f"RealSense {cfg.serial}" if cfg.serial else f"RealSense playback {cfg.playback}"
        self._host: ProcessHost | None = None
        self._ring: RingBuffer | None = None
        self._notify: Connection | None = None
        self._wake = asyncio.Event()
        self._child_gone = False
        self._ended = False
        self._last_seq = -1
        self._dropped = 0  # frames the device produced that the driver never received
        self._superseded = 0  # frames in the ring replaced by a newer one before this reader came
        self._intrinsics: Intrinsics | None = None
        self._desc: dict[str, Any] = {}
        self._fps = float(cfg.fps)
        self._clock_shift = 0.0
        self.last_receive_time = math.nan  # host monotonic time the driver received the last frame read

    @classmethod
    def from_config(cls, name: str, cfg: RealSenseCameraConfig, ctx: BuildContext) -> RealSenseCamera:
        return cls(name, cfg, ctx.clock)

    # ------------------------------------------------------------------ properties
    @property
    def serial(self) -> str:
        found = str(self._desc.get("info", {}).get("serial", ""))
        return found or self.cfg.serial

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise DeviceClosedError("intrinsics are known once the camera is open", device=self.name)
        return self._intrinsics

    @property
    def extrinsics(self) -> Extrinsics:
        return self._extrinsics

    @property
    def rate_hz(self) -> float:
        return self._fps

    @property
    def dropped_frames(self) -> int:
        return self._dropped + self._superseded

    @property
    def driver_pid(self) -> int | None:
        """Process id of the driver process while open (diagnostics)."""
        return self._host.pid if self._host is not None else None

    def info(self) -> DeviceInfo:
        dev = self._desc.get("info", {})
        extra = {"sdk": str(self._desc.get("sdk") or sdk_version())}
        if self.cfg.playback is not None:
            extra["playback"] = str(self.cfg.playback)
        if self._desc.get("auto_exposure_priority") is not None:
            extra["auto_exposure_priority"] = str(self._desc["auto_exposure_priority"])
        for key in ("product_line", "usb", "recommended_firmware"):
            if dev.get(key):
                extra[key] = str(dev[key])
        if self._intrinsics is not None:
            extra["depth_scale"] = f"{self._intrinsics.depth_scale:g}"
            extra["stream"] = f"{self._intrinsics.width}x{self._intrinsics.height}@{self._fps:g}"
        return DeviceInfo(
            kind="camera",
            backend="realsense",
            model=str(dev.get("model", "")),
            serial=self.serial,
            firmware=str(dev.get("firmware", "")),
            extra=extra,
        )

    # ------------------------------------------------------------------ lifecycle
    def _spec(self, shm_name: str, notify: Connection) -> DriverSpec:
        cfg = self.cfg
        return DriverSpec(
            name=self.name,
            serial=cfg.serial,
            playback=str(cfg.playback) if cfg.playback is not None else None,
            playback_real_time=cfg.playback_real_time,
            width=cfg.width,
            height=cfg.height,
            depth_width=cfg.depth_width if cfg.depth_width is not None else cfg.width,
            depth_height=cfg.depth_height if cfg.depth_height is not None else cfg.height,
            fps=int(cfg.fps),
            auto_exposure_priority=cfg.auto_exposure_priority,
            shm_name=shm_name,
            ring_capacity=RING_CAPACITY,
            notify=notify,
        )

    async def _open(self) -> None:
        cfg = self.cfg
        shm_name = f"vrs_{os.getpid()}_{uuid.uuid4().hex[:10]}"
        self._ring = RingBuffer(ring_fields(cfg.width, cfg.height), RING_CAPACITY, shm_name=shm_name, create=True)
        reader, writer = mp.get_context("spawn").Pipe(duplex=False)
        self._notify = reader
        host = ProcessHost(
            self.name,
            functools.partial(self._factory, self._spec(shm_name, writer)),
            start_timeout=cfg.start_timeout_s,
            call_timeout=cfg.timeout_s,
            cycle_hz=_CYCLE_HZ,
        )
        self._host = host
        try:
            try:
                await host.start()
            finally:
                writer.close()  # the child holds its own copy; EOF on the reader means it is gone
        except HalTimeoutError:
            await self._teardown()
            raise HalTimeoutError(
                f"{self._label} did not start streaming within {cfg.start_timeout_s:g} s "
                "(is it on a USB3 port and not in use by another process?); driver process killed",
                device=self.name,
            ) from None
        except BaseException:
            await self._teardown()
            raise
        # the driver stamps with time.monotonic(); the runtime clock is that clock, or a fixed shift of it
        shift = self._clock.now() - time.monotonic()
        self._clock_shift = 0.0 if abs(shift) < 1e-4 else shift
        loop = asyncio.get_running_loop()
        os.set_blocking(reader.fileno(), False)
        loop.add_reader(reader.fileno(), self._on_notify)
        try:
            desc = await host.call("describe")
        except BaseException:
            await self._teardown()
            raise
        self._desc = desc
        intr = desc["intrinsics"]
        self._intrinsics = Intrinsics(
            width=intr["width"],
            height=intr["height"],
            fx=intr["fx"],
            fy=intr["fy"],
            cx=intr["cx"],
            cy=intr["cy"],
            depth_scale=float(desc["depth_scale"]),
        )
        self._fps = float(desc["fps"])
        log.info(
            "realsense.open",
            camera=self.name,
            source=desc["source"],
            model=desc["info"].get("model"),
            serial=desc["info"].get("serial"),
            firmware=desc["info"].get("firmware"),
            sdk=desc["sdk"],
            depth_scale=desc["depth_scale"],
        )

    def _on_notify(self) -> None:
        reader = self._notify
        if reader is None:
            return
        try:
            data = os.read(reader.fileno(), 65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if data:
            if NOTIFY_ENDED in data:
                self._ended = True
            self._wake.set()
            return
        self._driver_gone()  # EOF: the driver process exited

    def _driver_gone(self) -> None:
        """The driver process exited unasked: tell fault subscribers once."""
        if self._child_gone:
            return
        self._child_gone = True
        self._remove_reader()
        self._wake.set()
        if self.is_open:
            detail = f"{self._label}: driver process exited"
            self._emit_fault(DeviceFault(self.name, FaultKind.DISCONNECTED, detail, self._clock.now()))

    def _remove_reader(self) -> None:
        reader = self._notify
        if reader is None or self._loop is None:
            return
        try:
            self._loop.remove_reader(reader.fileno())
        except (ValueError, OSError, RuntimeError):
            pass

    async def _teardown(self) -> None:
        self._remove_reader()
        host, self._host = self._host, None
        if host is not None:
            await host.close()
        if self._notify is not None:
            self._notify.close()
            self._notify = None
        ring, self._ring = self._ring, None
        if ring is not None:
            ring.close()

    async def _close(self) -> None:
        await self._teardown()

    # ------------------------------------------------------------------ reading
    async def read(self, timeout: float) -> RGBDFrame:
        self._check_open()
        ring, host = self._ring, self._host
        if ring is None or host is None:
            raise DeviceClosedError("camera is not open", device=self.name)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while ring.count - 1 <= self._last_seq:
            if self._child_gone or not host.alive:
                if not host.hung:
                    self._driver_gone()
                raise HalConnectionError(f"{self._label}: driver process is not running", device=self.name)
            if self._ended:
                raise self._ended_error()
            self._wake.clear()
            if ring.count - 1 > self._last_seq:
                break
            remaining = deadline - loop.time()
            if remaining <= 0:
                await self._raise_timeout(timeout)
            try:
                async with asyncio.timeout(remaining):
                    await self._wake.wait()
            except TimeoutError:
                await self._raise_timeout(timeout)
        entry = ring.latest()
        if entry is None:
            raise HalConnectionError(f"{self._label}: frame ring is empty after a write", device=self.name)
        # read() returns the newest frame: any the driver put in the ring since the last read
        # (a slow reader) never reach one, and count as dropped like the device's own losses
        self._superseded += entry.seq - self._last_seq - 1
        self._last_seq = entry.seq
        self._dropped = int(entry["dropped"])
        self.last_receive_time = entry.t
        return RGBDFrame(
            seq=entry.seq,
            t_host=float(entry["t_host"]) + self._clock_shift,
            t_device=float(entry["t_device"]),
            color=entry["color"],
            depth=entry["depth"],
            serial=self.serial,
        )

    async def _raise_timeout(self, timeout: float) -> None:
        detail = ""
        host = self._host
        if host is not None and host.alive:
            try:
                st = await host.call("status", timeout=min(0.5, self.cfg.timeout_s))
            except (HalTimeoutError, HalConnectionError):
                st = None
            if st is not None and st["ended"]:
                self._ended = True
                raise self._ended_error() from None
            if st is not None and st["last_error"]:
                detail = f" (last driver error: {st['last_error']})"
        raise HalTimeoutError(f"no new frame from {self._label} within {timeout:.3f} s{detail}", device=self.name)

    def _ended_error(self) -> HalConnectionError:
        frames = self._ring.count if self._ring is not None else self._last_seq + 1
        return HalConnectionError(
            f"{self._label}: the stream ended after {frames} frames (end of the recording)",
            device=self.name,
        )

    async def status(self) -> dict[str, Any]:
        """Driver counters: frames, dropped, incomplete, errors, timestamp domain, clock offset."""
        self._check_open()
        host = self._host
        if host is None:
            raise DeviceClosedError("camera is not open", device=self.name)
        st: dict[str, Any] = await host.call("status")
        return st
