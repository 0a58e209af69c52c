"""Recorder figures: cost of EpisodeWriter.append, writer-thread throughput, and the 20 Hz
event loop's tick lateness while a run is being recorded (the writer thread compresses and writes
in the background; this shows what that costs the loop).

    MUJOCO_GL=egl .venv/bin/python tools/bench_recorder.py [--seconds 10] [--out DIR]

Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path

import numpy as np

from vista_rt.recording import Recorder, open_recording

W_GLOBAL, H_GLOBAL = 320, 240
W_WRIST, H_WRIST = 424, 240


def tick_records(i: int, rng: np.random.Generator) -> dict[str, dict[str, object]]:
    """One 20 Hz tick's worth of records, shaped as the runtime's rings (fresh arrays, like ring reads)."""
    t = i * 0.05
    return {
        "arm": {
            "tcp_pose": np.array([0.0, -0.3, 0.25 - 0.001 * i, 3.14, 0.0, 0.0]),
            "joints": rng.random(6),
            "tcp_speed": rng.random(6),
            "tcp_force": rng.random(6),
            "t_controller": np.array(t),
            "safety_mode": np.array(1, np.int32),
            "program_running": np.array(True),
            "connected": np.array(True),
        },
        "gripper": {
            "width": np.array(0.08),
            "speed": np.array(0.0),
            "force": np.array(0.0),
            "moving": np.array(False),
            "fault": np.array(0, np.int32),
        },
        "perception": {
            "vdf": rng.random((16, 4), dtype=np.float32) * 1e-3,
            "energy": np.array(0.001),
            "c_raw": np.array(0.2),
            "c_t": np.array(0.2),
            "status": np.array(0, np.int32),
            "valid": np.array(True),
            "frame_t": np.array(t),
        },
        "action": {
            "tcp_target": rng.random(6),
            "gripper_delta": np.array(-0.002),
            "gripper_target": np.array(0.07),
            "sent_arm": np.array(True),
            "sent_gripper": np.array(True),
            "level": np.array(0, np.int32),
            "obs_t": np.array(t),
            "capture_t": np.array(t),
        },
    }


def camera_frame(w: int, h: int, i: int) -> dict[str, object]:
    """A smooth synthetic RGB-D frame (renders compress like this, unlike random noise)."""
    x = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :]
    y = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    color = np.empty((h, w, 3), np.uint8)
    color[..., 0] = (200 * x + 20 * y + i) % 256
    color[..., 1] = 120 + 60 * y
    color[..., 2] = 80
    depth = (0.3 + 0.2 * x + 0.1 * y).astype(np.float32)
    return {"color": color, "depth": depth, "seq": np.array(i, np.int64), "t_device": np.array(i * 0.05)}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def bench_append(out: Path, n: int) -> None:
    rng = np.random.default_rng(0)
    rec = Recorder(out, {"task": "bench-append", "seed": 0}, flush_interval_s=0.5, max_pending_bytes=1 << 30)
    ep = rec.start_episode(0)
    costs: dict[str, list[float]] = {}
    frames = [camera_frame(W_WRIST, H_WRIST, i) for i in range(8)]
    for i in range(n):
        for stream, fields in tick_records(i, rng).items():
            t0 = time.perf_counter()
            ep.append(stream, i * 0.05, **fields)  # type: ignore[arg-type]
            costs.setdefault(stream, []).append(time.perf_counter() - t0)
        if i % 4 == 0:  # 500 frames (350 MiB queued) is plenty for the statistics
            t0 = time.perf_counter()
            ep.append("camera/wrist", i * 0.05, **frames[i % 8])  # type: ignore[arg-type]
            costs.setdefault("camera/wrist", []).append(time.perf_counter() - t0)
    ep.end({})
    rec.close()
    print(f"append cost over {n} records per stream (us):")
    print(f"  {'stream':14s} {'fields':>6s} {'p50':>7s} {'p99':>7s} {'max':>7s}")
    n_fields = {s: len(f) for s, f in tick_records(0, rng).items()} | {"camera/wrist": 4}
    for stream, c in costs.items():
        us = [v * 1e6 for v in c]
        print(f"  {stream:14s} {n_fields[stream]:6d} {pct(us, 50):7.1f} {pct(us, 99):7.1f} {max(us):7.1f}")


async def loop_lateness(seconds: float, rec: Recorder | None) -> list[float]:
    """A 20 Hz loop on absolute deadlines; each tick appends a full tick's records when recording."""
    rng = np.random.default_rng(1)
    ep = rec.start_episode(0) if rec is not None else None
    g_frames = [camera_frame(W_GLOBAL, H_GLOBAL, i) for i in range(8)]
    w_frames = [camera_frame(W_WRIST, H_WRIST, i) for i in range(8)]
    period = 0.05
    start = time.monotonic() + period
    late: list[float] = []
    i = 0
    while True:
        deadline = start + i * period
        if deadline - start > seconds:
            break
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        late.append(time.monotonic() - deadline)
        if ep is not None:
            for stream, fields in tick_records(i, rng).items():
                ep.append(stream, i * period, **fields)  # type: ignore[arg-type]
            ep.append("camera/global", i * period, **g_frames[i % 8])  # type: ignore[arg-type]
            ep.append("camera/wrist", i * period, **w_frames[i % 8])  # type: ignore[arg-type]
        i += 1
    if ep is not None:
        await asyncio.to_thread(ep.end, {})
    return late


def bench_loop(out: Path, seconds: float) -> None:
    idle = asyncio.run(loop_lateness(seconds, None))
    rec = Recorder(out, {"task": "bench-loop", "seed": 0}, flush_interval_s=0.5)
    t0 = time.perf_counter()
    busy = asyncio.run(loop_lateness(seconds, rec))
    rec.close()
    wall = time.perf_counter() - t0
    print(f"20 Hz loop lateness over {seconds:.0f} s (ms), recording 2 cameras + arm/gripper/perception/action:")
    for name, late in (("no recorder", idle), ("recording", busy)):
        ms = [v * 1e3 for v in late]
        print(f"  {name:12s} p50 {pct(ms, 50):6.2f}  p99 {pct(ms, 99):6.2f}  max {max(ms):6.2f}  ({len(ms)} ticks)")
    r = open_recording(rec.path)
    e = r.episode(0)
    size = sum(f.stat().st_size for f in rec.path.rglob("*") if f.is_file())
    frames = len(e.stream("camera/wrist"))
    print(
        f"  recorded {frames} wrist + {len(e.stream('camera/global'))} global frames, "
        f"{size / 2**20:.1f} MiB on disk ({size / max(1.0, seconds) / 2**20:.2f} MiB/s), "
        f"{rec.flush_count} flushes, close after {wall - seconds:.2f} s"
    )


def bench_throughput(out: Path, n: int) -> None:
    rng = np.random.default_rng(2)
    rec = Recorder(out, {"task": "bench-throughput", "seed": 0}, flush_interval_s=1.0, on_full="block")
    ep = rec.start_episode(0)
    g_frames = [camera_frame(W_GLOBAL, H_GLOBAL, i) for i in range(8)]
    w_frames = [camera_frame(W_WRIST, H_WRIST, i) for i in range(8)]
    t0 = time.perf_counter()
    for i in range(n):
        for stream, fields in tick_records(i, rng).items():
            ep.append(stream, i * 0.05, **fields)  # type: ignore[arg-type]
        ep.append("camera/global", i * 0.05, **g_frames[i % 8])  # type: ignore[arg-type]
        ep.append("camera/wrist", i * 0.05, **w_frames[i % 8])  # type: ignore[arg-type]
    ep.end({})
    dt = time.perf_counter() - t0
    rec.close()
    e = open_recording(rec.path).episode(0)
    if len(e.stream("camera/wrist")) != n:
        raise RuntimeError(f"throughput run lost frames: {len(e.stream('camera/wrist'))} of {n}")
    sim_s = n * 0.05
    print(
        f"writer throughput: {n} ticks ({sim_s:.0f} s at 20 Hz, {2 * n} frames) written in {dt:.2f} s "
        f"= {sim_s / dt:.1f}x real time ({1e3 * dt / n:.2f} ms per tick)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of the loop-lateness runs")
    ap.add_argument("--out", type=Path, help="directory for the bench recordings (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        bench_append(out, 2000)
        bench_throughput(out, 400)
        bench_loop(out, args.seconds)


if __name__ == "__main__":
    main()
