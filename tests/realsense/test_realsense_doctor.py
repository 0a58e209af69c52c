"""hw.doctor.check_devices on a real-backend config (RealSense playback + failing devices) and on the sim."""

from __future__ import annotations

import asyncio
import json
import os
import re
import time
from pathlib import Path

import numpy as np

from hw.config import HalConfig
from hw.doctor import CheckStatus, check_devices, format_table


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()


def test_doctor_reports_each_device_with_status_and_one_line_detail(recording: Path, tmp_path: Path) -> None:
    mount = np.eye(4)
    mount[:3, 3] = [0.4, 0.0, 0.6]
    ext = tmp_path / "global.json"
    ext.write_text(json.dumps({"parent": "base", "matrix": mount.tolist()}))
    cfg = HalConfig.model_validate(
        {
            # an arm config the backend refuses at build time (no network is touched)
            "arm": {"backend": "ur3", "host": "127.0.0.1", "rtde_port": 39004},
            "gripper": {"backend": "dynamixel", "port": str(tmp_path / "no-such-tty")},
            "cameras": {
                "global": {
                    "backend": "realsense",
                    "playback": str(recording),
                    "width": 640,
                    "height": 480,
                    "extrinsics_file": str(ext),
                },
                "wrist": {"backend": "realsense", "serial": "123456789012", "start_timeout_s": 5.0},
            },
        }
    )
    t0 = time.monotonic()
    rows = asyncio.run(check_devices(cfg, MonotonicClock(), samples=8))
    assert time.monotonic() - t0 < 15.0
    by = {r.role: r for r in rows}
    assert [r.role for r in rows] == ["arm", "gripper", "cameras.global", "cameras.wrist"]
    assert by["arm"].status is CheckStatus.FAIL and "cannot build" in by["arm"].detail
    assert by["gripper"].status is CheckStatus.FAIL and "unreachable" in by["gripper"].detail
    assert not by["gripper"].reachable
    cam = by["cameras.global"]
    # the recording skips frame numbers 7 and 8: the only thing to warn about (the playback
    # pipeline's queue may drop more on a loaded machine; those are counted as well)
    dropped = re.search(r"(\d+) frames dropped", cam.detail)
    assert cam.status is CheckStatus.WARN and dropped is not None and int(dropped.group(1)) >= 2, cam.detail
    assert "extrinsics" not in cam.detail  # calibrated by extrinsics_file
    assert cam.reachable and cam.serial == "SW-0001" and "sdk 2.54.2" in cam.versions
    assert cam.expected_hz == 30.0 and cam.rate_hz is not None and 20.0 < cam.rate_hz < 40.0
    wrist = by["cameras.wrist"]
    assert wrist.status is CheckStatus.FAIL and "123456789012" in wrist.detail and "connected: none" in wrist.detail
    assert all("\n" not in r.detail for r in rows)
    table = format_table(rows)
    assert len(table.splitlines()) == 1 + len(rows)
    assert "FAIL" in table and "SW-0001" in table


def test_doctor_on_the_simulated_hal_reads_arm_safety_and_rates() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    rows = asyncio.run(check_devices(HalConfig(), MonotonicClock(), samples=4))
    by = {r.role: r for r in rows}
    assert set(by) == {"arm", "gripper", "cameras.global", "cameras.wrist"}
    assert all(r.reachable for r in rows), [r.detail for r in rows]
    assert by["arm"].safety.startswith("normal")
    assert by["arm"].status is not CheckStatus.FAIL
    assert all(r.rate_hz is not None and r.rate_hz > 0 for r in rows)
