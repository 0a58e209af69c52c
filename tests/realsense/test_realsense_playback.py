"""A software device recorded with rs.recorder, replayed with ``playback:`` through RealSenseCamera.

The recording keeps the depth sensor's units, so here rs.align places every depth pixel and the
aligned depth can be compared with the analytic plane seen from the colour camera.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hw.config import RealSenseCameraConfig
from hw.errors import HalConnectionError
from hw.realsense.camera import RealSenseCamera
from hw.realsense.softdev import SyntheticScene

from .conftest import RECORDED_FRAMES, RECORDED_SKIP


def playback_camera(path: Path, scene: SyntheticScene, *, real_time: bool) -> RealSenseCamera:
    cfg = RealSenseCameraConfig(
        backend="realsense",
        playback=path,
        playback_real_time=real_time,
        width=scene.width,
        height=scene.height,
        fps=scene.fps,
    )
    return RealSenseCamera("global", cfg)


def check_alignment(depth: np.ndarray[Any, Any], scene: SyntheticScene) -> int:
    """Aligned depth at colour pixels equals the plane along the colour ray; the hole stays 0."""
    u0, v0, u1, v1 = scene.hole
    checked = 0
    for v in range(4, scene.height - 4, 23):
        for u in range(4, scene.width - 4, 29):
            ud, vd = scene.depth_pixel_of(u, v)
            if not (3 <= ud < scene.width - 3 and 3 <= vd < scene.height - 3):
                continue  # outside the depth camera's view
            near_hole = u0 - 3 <= ud <= u1 + 3 and v0 - 3 <= vd <= v1 + 3
            inside_hole = u0 + 3 <= ud <= u1 - 3 and v0 + 3 <= vd <= v1 - 3
            got = float(depth[v, u])
            if inside_hole:
                assert got == 0.0, f"colour pixel ({u},{v}) sees the depth hole but has depth {got}"
            elif not near_hole:
                want = scene.expected_aligned_depth(u, v)
                assert got == pytest.approx(want, abs=2e-3), f"colour pixel ({u},{v}): {got} m, plane {want} m"
                checked += 1
    return checked


def test_playback_alignment_intrinsics_timestamps_and_drops(recording: Path, recorded_scene: SyntheticScene) -> None:
    asyncio.run(_playback(recording, recorded_scene))


async def _playback(recording: Path, scene: SyntheticScene) -> None:
    frames = []
    async with playback_camera(recording, scene, real_time=False) as cam:
        intr = cam.intrinsics
        lens = scene.color_lens
        assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (
            scene.width,
            scene.height,
            lens.fx,
            lens.fy,
            lens.cx,
            lens.cy,
        )
        assert intr.depth_scale == pytest.approx(scene.depth_scale, rel=1e-6)
        assert cam.serial == scene.serial
        assert cam.info().extra["playback"] == str(recording)
        with pytest.raises(HalConnectionError, match="ended after"):
            while True:
                f = await cam.read(1.0)
                frames.append((f, cam.dropped_frames))
        status = await cam.status()
    # Non-real-time playback reads the file as fast as the pipeline takes it. Frames are lost in
    # three places, and every loss must be counted, nothing else: the two frames the recording
    # skips, any the pipeline's queue drops (the driver sees gaps in the frame numbers), and any
    # the driver put in the ring that a newer one replaced before the reader came (a loaded
    # machine). A drop counter sees gaps after the driver's first frame only.
    assert frames, "no frame came back from the recording"
    seen = [int(f.color[0, 0, 2]) for f, _ in frames]
    assert not set(seen) & RECORDED_SKIP, f"skipped frames {sorted(set(seen) & RECORDED_SKIP)} came back"
    assert len(seen) >= RECORDED_FRAMES // 2, f"only {len(seen)} of {RECORDED_FRAMES} frames came back"
    assert status["frames"] == frames[-1][0].seq + 1  # the driver's frames, read or replaced
    first = seen[0] - frames[0][1]  # the driver's first frame: the first read counts those before it
    assert 0 <= first < min(RECORDED_SKIP), f"playback began at frame {first}, after the recorded gap"
    missing = set(range(first, max(seen))) - set(seen)
    assert missing >= RECORDED_SKIP
    assert frames[-1][1] == len(missing)
    assert status["frames"] + status["dropped"] == max(seen) - first + 1
    hole_and_plane = check_alignment(frames[0][0].depth, scene)
    assert hole_and_plane > 100
    t_host = [f.t_host for f, _ in frames]
    assert all(b > a for a, b in itertools.pairwise(t_host))
    assert seen == sorted(seen)
    for (f, dropped), k in zip(frames, seen, strict=True):
        assert np.array_equal(f.color, scene.color_image(k))
        assert f.t_device == pytest.approx(scene.timestamp_ms(k) / 1000.0, abs=1e-6)  # the recorded clock
        assert dropped == len(set(range(first, k)) - set(seen)), f"frame {k}: {dropped} drops counted"
        assert np.array_equal(f.depth, frames[0][0].depth)  # the scene is static


def test_real_time_playback_keeps_the_recorded_rate(recording: Path, recorded_scene: SyntheticScene) -> None:
    asyncio.run(_real_time(recording, recorded_scene))


async def _real_time(recording: Path, scene: SyntheticScene) -> None:
    async with playback_camera(recording, scene, real_time=True) as cam:
        first = await cam.read(2.0)
        t0 = time.monotonic()
        last = first
        while last.t_device - first.t_device < 0.3:
            last = await cam.read(1.0)
        elapsed = time.monotonic() - t0
        span = last.t_device - first.t_device
        assert elapsed > 0.7 * span, f"{span:.3f} s of recording played in {elapsed:.3f} s: not real time"
        check_alignment(last.depth, scene)


def test_a_slow_reader_counts_the_frames_it_never_saw(recording: Path, recorded_scene: SyntheticScene) -> None:
    asyncio.run(_slow_reader(recording, recorded_scene))


async def _slow_reader(recording: Path, scene: SyntheticScene) -> None:
    """At 30 fps a reader that comes every 0.1 s gets the newest frame; the ones in between count."""
    got: list[tuple[int, int, int]] = []  # (frame, ring seq, dropped so far)
    async with playback_camera(recording, scene, real_time=True) as cam:
        with pytest.raises(HalConnectionError, match="ended after"):
            while True:
                f = await cam.read(1.0)
                got.append((int(f.color[0, 0, 2]), f.seq, cam.dropped_frames))
                await asyncio.sleep(0.1)
        status = await cam.status()
    assert len(got) >= 3
    assert status["frames"] == got[-1][1] + 1
    superseded = [b[1] - a[1] - 1 for a, b in itertools.pairwise(got)]
    assert sum(superseded) > 0, "a reader three frame periods late saw every frame"
    first = got[0][0] - got[0][2]
    for i, (k, _seq, dropped) in enumerate(got):
        assert dropped == k - first - i, f"frame {k}: {dropped} drops counted, {k - first - i} never read"
    assert status["frames"] + status["dropped"] == got[-1][0] - first + 1
