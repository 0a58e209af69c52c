"""RealSense backend benchmark: read latency through the driver-process boundary.

    .venv/bin/python tools/bench_realsense.py [--width 640 --height 480 --fps 30 --seconds 10]

A live ``rs.software_device`` (hw.realsense.softdev) stamps each frame with the host's monotonic
clock when it is pushed, and streams through the real RealSenseCamera: driver process,
``rs.pipeline``, ``rs.align``, depth conversion, shared-memory ring, notification pipe. The
reader awaits every frame (``read(timeout)``) on the event loop and prints, p50 / p99 / max:

  push -> read:     push into the SDK until ``read()`` returns (SDK pipeline + align + ring + wake + copy);
  receive -> read:  the driver got the frame set from the pipeline until ``read()`` returns
                    (align + conversion + ring write + pipe wake-up + copy out of shared memory);
  driver work:      the driver's share of that (align + conversion + ring write + notification);
  loop lateness:    a 200 Hz asyncio ticker running beside the reader, and the same ticker
                    before the camera opened (idle reference on this machine, as loaded as it is).

Nothing is asserted: it prints figures.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hw.config import RealSenseCameraConfig
from hw.realsense.camera import RealSenseCamera
from hw.realsense.softdev import SyntheticScene, software_driver


def _fmt(name: str, xs: list[float]) -> str:
    a = np.asarray(xs) * 1000.0
    p50, p99 = np.percentile(a, 50), np.percentile(a, 99)
    return f"{name:<18} n={a.size:<5d} p50 {p50:6.2f} ms   p99 {p99:6.2f} ms   max {a.max():6.2f} ms"


async def run(width: int, height: int, fps: int, seconds: float) -> None:
    scene = SyntheticScene(
        width=width,
        height=height,
        fps=fps,
        host_clock=True,
        hole=(width // 16, height // 12, width // 5, height // 5),
    )
    cfg = RealSenseCameraConfig(backend="realsense", serial=scene.serial, width=width, height=height, fps=fps)
    cam = RealSenseCamera("bench", cfg, driver_factory=functools.partial(software_driver, scene=scene))
    push_to_read: list[float] = []
    receive_to_read: list[float] = []
    lateness: list[float] = []
    stop = asyncio.Event()

    async def ticker() -> None:
        period = 0.005
        nxt = time.monotonic() + period
        while not stop.is_set():
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            lateness.append(max(0.0, time.monotonic() - nxt))
            nxt += period

    # reference: the same ticker with no camera, on this machine as loaded as it is now
    tick = asyncio.create_task(ticker())
    await asyncio.sleep(min(3.0, seconds))
    stop.set()
    await tick
    idle = list(lateness)
    lateness.clear()
    stop.clear()

    t_open = time.monotonic()
    async with cam:
        opened = time.monotonic() - t_open
        tick = asyncio.create_task(ticker())
        for _ in range(5):  # warm-up
            await cam.read(1.0)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            frame = await cam.read(1.0)
            now = time.monotonic()
            push_to_read.append(now - frame.t_device)
            receive_to_read.append(now - cam.last_receive_time)
        stop.set()
        await tick
        status = await cam.status()
    print(f"RealSense backend, live software device {width}x{height} @ {fps} fps, {seconds:g} s")
    print(f"open (spawn driver, start pipeline): {opened * 1000:.0f} ms")
    print(_fmt("push -> read", push_to_read))
    print(_fmt("receive -> read", receive_to_read))
    print(
        f"{'driver work':<18} p50 {status['work_ms_p50']:6.2f} ms   p99 {status['work_ms_p99']:6.2f} ms"
        "   (receive -> aligned, converted, in the ring, reader woken)"
    )
    print(_fmt("loop lateness", lateness))
    print(_fmt("  idle reference", idle))
    print(
        f"frames delivered {status['frames']}, read {len(push_to_read)}, "
        f"dropped {status['dropped']}, driver errors {status['errors']}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    asyncio.run(run(args.width, args.height, args.fps, args.seconds))


if __name__ == "__main__":
    main()
