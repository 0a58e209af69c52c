"""Per-frame latency of the whole vision engine (network + tracker + post-processing + VDF +
energy) on a 640×480 wrist frame with 2 CPU threads, and RSS at start and end.

    MUJOCO_GL=egl .venv/bin/python tools/bench_perception.py --frames 10000

The frame is a real sim wrist render (gripper open, then a closed variant) resized to
640×480 with intrinsics scaled to match, so the masks and point counts are realistic.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_mib() -> float:
    with Path("/proc/self/status").open() as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    import cv2
    import torch
    from train_segnet import EVAL_SEED0, capture

    from hw.types import RGBDFrame
    from vista_rt.config import EnergyConfig
    from vista_rt.perception.engine import VisionPerception, load_segnet

    torch.set_num_threads(args.threads)
    cap = capture(1, EVAL_SEED0 + 999, "eval", every=20, progress=False)
    h0, w0 = cap.samples[0].depth.shape
    sx, sy = 640 / w0, 480 / h0
    K = cap.K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    frames = [
        (
            np.asarray(cv2.resize(s.color, (640, 480)), dtype=np.uint8),
            np.asarray(cv2.resize(s.depth, (640, 480), interpolation=cv2.INTER_NEAREST), dtype=np.float32),
            s.gripper,
        )
        for s in cap.samples
    ]
    eng = VisionPerception(load_segnet(), K, cap.T_G_cam, 16, EnergyConfig(), threads=args.threads)
    for i in range(20):  # warm-up
        c, d, g = frames[i % len(frames)]
        eng.process(RGBDFrame(i, 0.0, 0.0, c, d, "bench"), g, 0.0)
    rss0 = rss_mib()
    lat = np.empty(args.frames)
    for i in range(args.frames):
        c, d, g = frames[i % len(frames)]
        t = time.perf_counter()
        eng.process(RGBDFrame(i, 0.0, 0.0, c, d, "bench"), g, 0.0)
        lat[i] = time.perf_counter() - t
        if (i + 1) % max(1, args.frames // 5) == 0:
            print(f"  {i + 1}/{args.frames} frames, RSS {rss_mib():.1f} MiB", flush=True)
    rss1 = rss_mib()
    p50, p99 = np.percentile(lat, [50, 99]) * 1000
    print(
        f"640x480 wrist frame, {args.threads} threads, {args.frames} frames: "
        f"latency p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {lat.max() * 1000:.2f} ms (goal p99 <= 15 ms)"
    )
    print(f"RSS start {rss0:.1f} MiB, end {rss1:.1f} MiB (delta {rss1 - rss0:+.1f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
