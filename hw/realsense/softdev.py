"""A synthetic RGB-D camera built on the SDK's own ``rs.software_device``.

Tests and tools use it to exercise the real pyrealsense2 code paths without a camera:

* :class:`SyntheticScene` describes what the camera sees: depth and colour intrinsics, the
  depth-to-colour extrinsics, a tilted plane (depth) with a rectangular hole of invalid depth,
  a colour pattern that encodes the pixel position and the frame number, the device clock, and
  frame numbers to skip (dropped frames). It also gives the analytic answers a test compares
  with (:meth:`SyntheticScene.expected_aligned_depth`).
* :class:`SoftwareCamera` is a software device with a depth sensor (z16, read-only
  ``depth_units``) and a colour sensor (rgb8, writable ``auto_exposure_priority``) that pushes
  the scene's frames.
* :func:`record_bag` writes a scene to a ``.bag`` file with ``rs.recorder`` (pyrealsense2 2.54
  writes rosbag), which ``playback:`` in a camera's config replays.
* :func:`software_driver` is a driver factory for :class:`hw.realsense.camera.RealSenseCamera`
  that streams the scene live through the same driver as a real camera (in the driver's
  process, on an ``rs.context`` that holds only the software device).

SDK 2.54 limitation: the Python binding of ``rs.software_video_frame`` has no ``depth_units``
field, so live software depth frames report ``get_units() == 0`` and ``rs.align`` maps every
depth pixel to invalid. A recording keeps the sensor's ``depth_units`` option and its playback
restores the units, which is why alignment is checked on a recording of this scene.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyrealsense2 as rs

from hw.types import Intrinsics

Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
_IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True, slots=True)
class Pinhole:
    """Distortion-free pinhole intrinsics of one synthetic stream."""

    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True, slots=True)
class SyntheticScene:
    """What the synthetic camera sees, and when. Picklable (it crosses into driver processes)."""

    serial: str = "SW-0001"
    width: int = 640
    height: int = 480
    fps: int = 30
    depth_lens: Pinhole = Pinhole(fx=380.0, fy=380.0, cx=318.5, cy=241.0)
    color_lens: Pinhole = Pinhole(fx=430.0, fy=428.0, cx=322.0, cy=236.5)
    depth_scale: float = 0.00025  # metres per raw unit (the L515's unit)
    rotation: Mat3 = _IDENTITY  # depth -> colour, row-major
    translation: tuple[float, float, float] = (0.015, 0.0, 0.0)  # depth -> colour, metres
    plane_normal: tuple[float, float, float] = (0.0, 0.25, 1.0)  # depth frame; plane n·p = d
    plane_distance: float = 0.5
    hole: tuple[int, int, int, int] = (40, 40, 120, 100)  # depth pixels u0, v0, u1, v1 with raw 0
    t0_ms: float = 1_000_000.0  # device clock at frame 0
    host_clock: bool = False  # True: stamp frames with the host's monotonic clock (benchmarks)
    skip: frozenset[int] = field(default_factory=frozenset)  # frame numbers never produced
    n_frames: int = 0  # live streaming stops after this many frame numbers (0: never)
    firmware: str = "0.0.0-synthetic"
    model: str = "Synthetic RGB-D (software device)"

    # ------------------------------------------------------------------ truth
    def timestamp_ms(self, k: int) -> float:
        return self.t0_ms + 1000.0 * k / self.fps

    def color_intrinsics(self) -> Intrinsics:
        lens = self.color_lens
        return Intrinsics(self.width, self.height, lens.fx, lens.fy, lens.cx, lens.cy, self.depth_scale)

    def depth_metres(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        """The plane as the depth camera sees it (metres, before quantisation and the hole)."""
        lens = self.depth_lens
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        n = np.asarray(self.plane_normal, dtype=np.float64)
        denom = n[0] * (u - lens.cx) / lens.fx + n[1] * (v - lens.cy) / lens.fy + n[2]
        out: np.ndarray[Any, np.dtype[np.float64]] = self.plane_distance / denom
        return out

    def depth_raw(self) -> np.ndarray[Any, np.dtype[np.uint16]]:
        raw = np.rint(self.depth_metres() / self.depth_scale)
        if raw.min() < 1 or raw.max() > 65535:
            raise ValueError(f"synthetic plane leaves the z16 range at depth scale {self.depth_scale}")
        out = raw.astype(np.uint16)
        u0, v0, u1, v1 = self.hole
        out[v0:v1, u0:u1] = 0
        return out

    def color_image(self, k: int) -> np.ndarray[Any, np.dtype[np.uint8]]:
        """R = column mod 256, G = row mod 256, B = frame number mod 256."""
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[..., 0] = (np.arange(self.width) % 256).astype(np.uint8)[None, :]
        img[..., 1] = (np.arange(self.height) % 256).astype(np.uint8)[:, None]
        img[..., 2] = k % 256
        return img

    def expected_aligned_depth(self, u: float, v: float) -> float:
        """Depth (metres, colour frame z) of the plane along colour pixel (u, v)'s ray."""
        lens = self.color_lens
        ray = np.array([(u - lens.cx) / lens.fx, (v - lens.cy) / lens.fy, 1.0])
        rot = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        n_c = rot @ np.asarray(self.plane_normal, dtype=np.float64)  # plane normal in the colour frame
        # p_d = R^T (p_c - t);  n·p_d = d  <=>  (R n)·p_c = d + (R n)·t
        return float((self.plane_distance + n_c @ t) / (n_c @ ray))

    def depth_pixel_of(self, u: float, v: float) -> tuple[float, float]:
        """Where colour pixel (u, v) on the plane lands in the depth image."""
        z = self.expected_aligned_depth(u, v)
        lens = self.color_lens
        p_c = np.array([(u - lens.cx) / lens.fx * z, (v - lens.cy) / lens.fy * z, z])
        rot = np.asarray(self.rotation, dtype=np.float64)
        p_d = rot.T @ (p_c - np.asarray(self.translation, dtype=np.float64))
        d = self.depth_lens
        return float(d.fx * p_d[0] / p_d[2] + d.cx), float(d.fy * p_d[1] / p_d[2] + d.cy)


def _rs_intrinsics(scene: SyntheticScene, lens: Pinhole) -> Any:
    intr = rs.intrinsics()
    intr.width, intr.height = scene.width, scene.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = lens.fx, lens.fy, lens.cx, lens.cy
    intr.model = rs.distortion.none
    intr.coeffs = [0.0, 0.0, 0.0, 0.0, 0.0]
    return intr


def _video_stream(scene: SyntheticScene, kind: Any, fmt: Any, bpp: int, uid: int, lens: Pinhole) -> Any:
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = kind, 0, uid
    vs.width, vs.height, vs.fps = scene.width, scene.height, scene.fps
    vs.bpp, vs.fmt = bpp, fmt
    vs.intrinsics = _rs_intrinsics(scene, lens)
    return vs


class SoftwareCamera:
    """An ``rs.software_device`` with depth (z16) and colour (rgb8) sensors showing a scene."""

    def __init__(self, scene: SyntheticScene) -> None:
        self.scene = scene
        dev = rs.software_device()
        dev.update_info(rs.camera_info.name, scene.model)
        dev.register_info(rs.camera_info.serial_number, scene.serial)
        dev.register_info(rs.camera_info.firmware_version, scene.firmware)
        dev.register_info(rs.camera_info.product_line, "SW")
        self.device = dev
        self.depth_sensor = dev.add_sensor("Depth")
        self.color_sensor = dev.add_sensor("Color")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, scene.depth_scale)
        aep = rs.option_range()
        aep.min, aep.max, aep.step, aep.default = 0.0, 1.0, 1.0, 0.0
        self.color_sensor.add_option(rs.option.auto_exposure_priority, aep, True)
        self.depth_profile = self.depth_sensor.add_video_stream(
            _video_stream(scene, rs.stream.depth, rs.format.z16, 2, 0, scene.depth_lens)
        ).as_video_stream_profile()
        self.color_profile = self.color_sensor.add_video_stream(
            _video_stream(scene, rs.stream.color, rs.format.rgb8, 3, 1, scene.color_lens)
        ).as_video_stream_profile()
        ext = rs.extrinsics()
        ext.rotation = [c for row in zip(*scene.rotation, strict=True) for c in row]  # column-major
        ext.translation = list(scene.translation)
        self.depth_profile.register_extrinsics_to(self.color_profile, ext)
        self._depth_raw = scene.depth_raw()
        self._streaming = False
        self._next = 0  # next frame number to produce
        self._t_start = 0.0

    # ------------------------------------------------------------------ streaming by hand
    def start(self, sink: Any) -> None:
        """Open both sensors and start them into ``sink`` (an ``rs.syncer`` or frame queue)."""
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(sink)
        self.color_sensor.start(sink)
        self._streaming = True

    def stop(self) -> None:
        if not self._streaming:
            return
        self._streaming = False
        for sensor in (self.depth_sensor, self.color_sensor):
            sensor.stop()
            sensor.close()

    def push(self, k: int) -> bool:
        """Push frame number ``k`` of both streams; False (nothing pushed) if ``k`` is skipped."""
        if k in self.scene.skip:
            return False
        ts = time.monotonic() * 1000.0 if self.scene.host_clock else self.scene.timestamp_ms(k)
        domain = rs.timestamp_domain.global_time if self.scene.host_clock else rs.timestamp_domain.hardware_clock
        for sensor, profile, pixels, bpp in (
            (self.depth_sensor, self.depth_profile, self._depth_raw, 2),
            (self.color_sensor, self.color_profile, self.scene.color_image(k), 3),
        ):
            frame = rs.software_video_frame()
            frame.pixels = pixels  # the binding copies the buffer
            frame.bpp = bpp
            frame.stride = self.scene.width * bpp
            frame.timestamp = ts
            frame.domain = domain
            frame.frame_number = k
            frame.profile = profile
            sensor.on_video_frame(frame)
        return True

    # ------------------------------------------------------------------ live pacing
    @property
    def produced(self) -> int:
        """Frame numbers that came due so far (skipped ones included)."""
        return self._next

    def pump(self, now: float | None = None) -> int:
        """Push every frame that is due at the scene's frame rate since the first call.

        Returns how many frame numbers came due (skipped ones included)."""
        t = time.monotonic() if now is None else now
        if self._next == 0 and self._t_start == 0.0:
            self._t_start = t
        due = int((t - self._t_start) * self.scene.fps) + 1
        if self.scene.n_frames:
            due = min(due, self.scene.n_frames)
        if due - self._next > 2:  # we fell behind: produce only the newest, as a camera would
            self._next = due - 1
        produced = 0
        while self._next < due:
            self.push(self._next)
            self._next += 1
            produced += 1
        return produced


def record_bag(
    path: Path, scene: SyntheticScene, n_frames: int, *, frames: Iterable[int] | None = None, paced: bool = True
) -> Path:
    """Record frame numbers ``0..n_frames-1`` (minus ``scene.skip``) of a scene to a ``.bag`` file.

    The recorder stamps each frame with the host time it arrived, and real-time playback follows
    those stamps: ``paced`` pushes frames at the scene's rate so that the file plays back at it."""
    if path.suffix != ".bag":
        raise ValueError(f"pyrealsense2 2.54 records rosbag files: use a .bag path, got {path}")
    cam = SoftwareCamera(scene)
    recorder = rs.recorder(str(path), cam.device)
    sync = rs.syncer()
    cam.start(sync)
    t_start = time.monotonic()
    try:
        for k in frames if frames is not None else range(n_frames):
            if paced:
                time.sleep(max(0.0, t_start + k / scene.fps - time.monotonic()))
            cam.push(k)
            # drain so the syncer's queue never drops what the recorder already wrote
            while sync.poll_for_frames():
                pass
    finally:
        cam.stop()
        del recorder, sync, cam
        gc.collect()  # the bag is finalised when the recorder is destroyed
    if not path.is_file() or path.stat().st_size == 0:
        raise RuntimeError(f"rs.recorder wrote no file at {path}")
    return path


def software_driver(spec: Any, scene: SyntheticScene) -> Any:
    """Driver factory: stream ``scene`` live through :class:`hw.realsense.driver.RealSenseDriver`.

    Use with ``functools.partial(software_driver, scene=scene)`` as the camera's
    ``driver_factory``; it runs in the driver's process."""
    from hw.realsense.driver import RealSenseDriver, SoftwareSource

    return RealSenseDriver(spec, SoftwareSource(SoftwareCamera(scene)))
