"""Failure paths: missing camera, hanging start, bad configuration, dying driver, extrinsics files."""

from __future__ import annotations

import asyncio
import functools
import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hw.config import HalConfig, RealSenseCameraConfig
from hw.errors import DeviceClosedError, HalConfigError, HalConnectionError, HalTimeoutError
from hw.realsense.camera import RealSenseCamera, load_extrinsics
from hw.realsense.softdev import SyntheticScene, software_driver
from hw.registry import BuildContext, load_backend
from hw.types import DeviceFault, FaultKind

from .realsense_test_drivers import hanging_driver


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()


def cfg(**kw: Any) -> RealSenseCameraConfig:
    base: dict[str, Any] = {"backend": "realsense", "serial": "000000000000", "width": 160, "height": 120, "fps": 30}
    base.update(kw)
    return RealSenseCameraConfig(**base)


def test_missing_serial_lists_connected_cameras() -> None:
    async def main() -> None:
        cam = RealSenseCamera("global", cfg(serial="123456789012", start_timeout_s=10.0))
        t0 = time.monotonic()
        with pytest.raises(HalConnectionError) as exc:
            await cam.open()
        await cam.close()
        msg = str(exc.value)
        assert "123456789012" in msg and "connected: none" in msg  # no camera on this machine
        assert "\n" not in msg
        assert time.monotonic() - t0 < 8.0  # found out by querying devices, not by a 15 s pipeline start

    asyncio.run(main())


def test_start_that_hangs_holding_the_gil_times_out_without_stalling_the_loop() -> None:
    async def main() -> None:
        gaps: list[float] = []
        stop = asyncio.Event()

        async def ticker() -> None:
            last = time.monotonic()
            while not stop.is_set():
                await asyncio.sleep(0.005)
                now = time.monotonic()
                gaps.append(now - last)
                last = now

        task = asyncio.create_task(ticker())
        cam = RealSenseCamera(
            "wrist",
            cfg(serial="987654321098", start_timeout_s=1.0),
            driver_factory=functools.partial(hanging_driver, seconds=30),
        )
        t0 = time.monotonic()
        with pytest.raises(HalTimeoutError, match="987654321098"):
            await cam.open()
        elapsed = time.monotonic() - t0
        await cam.close()
        stop.set()
        await task
        assert 1.0 <= elapsed < 1.0 + 1.5
        assert max(gaps) < 0.05, f"event loop stalled {max(gaps) * 1000:.1f} ms"

    asyncio.run(main())


def test_missing_playback_file_is_a_config_error(tmp_path: Path) -> None:
    async def main() -> None:
        cam = RealSenseCamera("global", cfg(serial="", playback=tmp_path / "none.bag"))
        with pytest.raises(HalConfigError, match=r"none\.bag does not exist"):
            await cam.open()
        await cam.close()

    asyncio.run(main())


def test_unsupported_stream_lists_what_the_device_offers() -> None:
    async def main() -> None:
        scene = SyntheticScene(width=160, height=120, fps=30, hole=(10, 10, 20, 20))
        cam = RealSenseCamera(
            "global", cfg(serial=scene.serial, fps=15), driver_factory=functools.partial(software_driver, scene=scene)
        )
        with pytest.raises(HalConfigError, match=r"at 15 fps; it offers depth z16: 160x120@30; color rgb8: 160x120@30"):
            await cam.open()
        await cam.close()

    asyncio.run(main())


def test_driver_death_is_reported_as_fault_and_connection_error() -> None:
    async def main() -> None:
        scene = SyntheticScene(width=160, height=120, fps=30, hole=(10, 10, 20, 20))
        cam = RealSenseCamera(
            "global", cfg(serial=scene.serial), driver_factory=functools.partial(software_driver, scene=scene)
        )
        faults: list[DeviceFault] = []
        cam.subscribe_faults(faults.append)
        async with cam:
            await cam.read(2.0)
            pid = cam.driver_pid
            assert pid is not None
            os.kill(pid, signal.SIGKILL)
            with pytest.raises(HalConnectionError, match="driver process"):
                for _ in range(100):
                    await cam.read(1.0)
            assert [f.kind for f in faults] == [FaultKind.DISCONNECTED]
        await cam.close()  # idempotent
        with pytest.raises(DeviceClosedError):
            await cam.read(0.1)

    asyncio.run(main())


def test_read_timeout_when_no_frame_comes() -> None:
    async def main() -> None:
        scene = SyntheticScene(width=160, height=120, fps=30, hole=(10, 10, 20, 20), n_frames=1)
        cam = RealSenseCamera(
            "global", cfg(serial=scene.serial), driver_factory=functools.partial(software_driver, scene=scene)
        )
        async with cam:
            await cam.read(2.0)
            t0 = time.monotonic()
            with pytest.raises((HalTimeoutError, HalConnectionError)):
                await cam.read(0.2)
            assert time.monotonic() - t0 < 0.2 + 0.6

    asyncio.run(main())


def test_extrinsics_file_and_defaults(tmp_path: Path) -> None:
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    mat = np.eye(4)
    mat[:3, :3] = rot
    mat[:3, 3] = [0.01, 0.02, 0.03]
    good = tmp_path / "wrist.json"
    good.write_text(json.dumps({"parent": "gripper_root", "matrix": mat.tolist()}))
    ext = load_extrinsics(good, "wrist")
    assert ext.parent == "gripper_root" and np.array_equal(ext.matrix, mat)
    yml = tmp_path / "global.yaml"
    yml.write_text("parent: base\nmatrix:\n" + "".join(f"  - {row}\n" for row in mat.tolist()))
    assert np.array_equal(load_extrinsics(yml, "global").matrix, mat)
    assert load_extrinsics(None, "global").parent == "base"
    assert load_extrinsics(None, "wrist").parent == "gripper_root"
    assert np.array_equal(load_extrinsics(None, "wrist").matrix, np.eye(4))
    bad = mat.copy()
    bad[0, 0] = 2.0
    for payload, match in (
        ({"parent": "base", "matrix": bad.tolist()}, "not a proper rotation"),
        ({"parent": "base", "matrix": mat[:3].tolist()}, "4x4"),
        ({"parent": "tcp", "matrix": mat.tolist()}, "parent must be"),
        ({"matrix": mat.tolist()}, "must hold"),
    ):
        f = tmp_path / "bad.json"
        f.write_text(json.dumps(payload))
        with pytest.raises(HalConfigError, match=match):
            load_extrinsics(f, "wrist")
    with pytest.raises(HalConfigError, match="cannot read"):
        load_extrinsics(tmp_path / "missing.yaml", "wrist")
    # through the registry, as build_hal does it
    cls = load_backend("camera", "realsense")
    ctx = BuildContext(config=HalConfig(), clock=MonotonicClock(), lockstep=False)
    built = cls.from_config("wrist", cfg(extrinsics_file=good), ctx)
    assert isinstance(built, RealSenseCamera) and np.array_equal(built.extrinsics.matrix, mat)
    assert built.extrinsics.parent == "gripper_root"


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="whole number"):
        cfg(fps=20.5)
    with pytest.raises(ValueError, match="depth_width and depth_height"):
        cfg(depth_width=640)
    with pytest.raises(ValueError, match="'serial' or 'playback'"):
        cfg(serial="")
