"""A live rs.software_device streamed through RealSenseCamera (driver process, pipeline, ring).

(SDK 2.54's Python software frames carry no depth units, so rs.align cannot place live software
depth: alignment is checked on a recording of the same scene, in test_realsense_playback.)
"""

from __future__ import annotations

import asyncio
import functools
from typing import Any

import numpy as np
import pytest

from hw.config import RealSenseCameraConfig
from hw.errors import HalConnectionError
from hw.realsense.camera import RealSenseCamera
from hw.realsense.softdev import Pinhole, SyntheticScene, software_driver

SKIP = frozenset({12, 13, 14})
COLOR = Pinhole(fx=211.0, fy=209.5, cx=160.5, cy=119.0)
DEPTH = Pinhole(fx=190.0, fy=190.0, cx=158.0, cy=121.0)


def small_scene(**kw: Any) -> SyntheticScene:
    base: dict[str, Any] = {"width": 320, "height": 240, "fps": 30, "color_lens": COLOR, "depth_lens": DEPTH}
    base.update(kw)
    return SyntheticScene(**base)


def camera(scene: SyntheticScene, **cfg_kw: Any) -> RealSenseCamera:
    cfg = RealSenseCameraConfig(
        backend="realsense", serial=scene.serial, width=scene.width, height=scene.height, fps=scene.fps, **cfg_kw
    )
    return RealSenseCamera("wrist", cfg, driver_factory=functools.partial(software_driver, scene=scene))


def frame_index(color: np.ndarray[Any, Any], limit: int = 256) -> int:
    return int(color[0, 0, 2]) % limit  # the scene writes the frame number into blue


def test_intrinsics_depth_scale_and_info() -> None:
    asyncio.run(_intrinsics_depth_scale_and_info())


async def _intrinsics_depth_scale_and_info() -> None:
    scene = small_scene(depth_scale=0.0001)
    async with camera(scene, auto_exposure_priority=True) as cam:
        intr = cam.intrinsics
        assert (intr.width, intr.height) == (320, 240)
        assert (intr.fx, intr.fy, intr.cx, intr.cy) == (COLOR.fx, COLOR.fy, COLOR.cx, COLOR.cy)  # colour, not depth
        assert intr.depth_scale == pytest.approx(0.0001, rel=1e-6)
        info = cam.info()
        assert info.serial == scene.serial == cam.serial
        assert (info.kind, info.backend, info.model, info.firmware) == (
            "camera",
            "realsense",
            scene.model,
            scene.firmware,
        )
        assert info.extra["sdk"].startswith("2.54.")
        assert info.extra["auto_exposure_priority"] == "True"  # set on the colour sensor and read back
        assert cam.rate_hz == 30.0
        assert cam.extrinsics.parent == "gripper_root"  # wrist role, no extrinsics_file
        frame = await cam.read(2.0)
        assert frame.color.shape == (240, 320, 3) and frame.color.dtype == np.uint8
        assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.float32
        assert frame.serial == scene.serial


def test_timestamps_mapping_colour_and_drops() -> None:
    asyncio.run(_timestamps_mapping_colour_and_drops())


async def _timestamps_mapping_colour_and_drops() -> None:
    scene = small_scene(skip=SKIP, t0_ms=5_000_000.0)
    frames = []
    async with camera(scene) as cam:
        loop = asyncio.get_running_loop()
        while len(frames) < 24:
            f = await cam.read(1.0)
            frames.append((f, loop.time(), cam.last_receive_time, cam.dropped_frames))
        status = await cam.status()
    seqs = [f.seq for f, *_ in frames]
    assert seqs == sorted(set(seqs)), "a frame was returned twice or out of order"
    ks = [frame_index(f.color) for f, *_ in frames]
    for (f, *_), k in zip(frames, ks, strict=True):
        assert np.array_equal(f.color, scene.color_image(k)), "colour changed across the process boundary"
        assert f.t_device == pytest.approx(scene.timestamp_ms(k) / 1000.0, abs=1e-6)
    assert not SKIP & set(ks)
    t_host = np.array([f.t_host for f, *_ in frames])
    offsets = t_host - np.array([f.t_device for f, *_ in frames])
    assert np.all(np.diff(t_host) > 0), "t_host must be strictly increasing"
    assert np.all(np.diff(offsets) <= 1e-9), "the min-offset estimate can only fall while the window fills"
    # the estimate is the least-delayed frame's offset: at or below every frame's own receive offset
    receive_offsets = np.array([t_rx - f.t_device for f, _, t_rx, _ in frames])
    assert offsets[-1] <= receive_offsets.min() + 1e-9
    assert offsets[-1] > receive_offsets.min() - 0.25  # (bounds wide enough for a loaded CI machine)
    for f, t_return, t_receive, _ in frames:
        assert f.t_host <= t_receive + 1e-6 and t_receive <= t_return + 1e-6  # never in the future
        assert t_receive - f.t_host < 0.5
    # the three skipped frame numbers are counted once the stream has moved past them
    assert all(d == 0 for (*_, d), k in zip(frames, ks, strict=True) if k < min(SKIP))
    # (a loaded machine may drop more frames for real: the skipped numbers are the floor)
    after = [d for (*_, d), k in zip(frames, ks, strict=True) if k > max(SKIP)]
    assert after and all(d >= len(SKIP) for d in after)
    assert status["dropped"] >= len(SKIP)
    assert status["timestamp_domain"] == "hardware_clock"
    assert status["clock_offset"] == pytest.approx(offsets[-1], abs=0.25)


def test_end_of_stream_is_reported_not_a_timeout() -> None:
    asyncio.run(_end_of_stream_is_reported_not_a_timeout())


async def _end_of_stream_is_reported_not_a_timeout() -> None:
    scene = small_scene(n_frames=3)
    async with camera(scene) as cam:
        got = []
        with pytest.raises(HalConnectionError, match="ended after 3 frames"):
            for _ in range(10):
                got.append(await cam.read(0.5))
        assert [frame_index(f.color) for f in got][-1] == 2
