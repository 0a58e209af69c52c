"""Runtime benchmark: tick lateness under load, ring-buffer rates, sim step and render cost.

    MUJOCO_GL=egl .venv/bin/python tools/bench_runtime.py [--seconds 20]

Prints, in one run:
  1. reference: lateness of an idle 20 Hz asyncio loop (nothing else running);
  2. the real-time service on the simulated HAL (physics thread stepping with wall time,
     both cameras rendering, oracle perception, the scripted grasp controller) with a
     policy-sized torch load (a Conv1d UNet-like stack, 2 threads) run off the loop at every
     policy tick: per-task lateness p50/p99/max and the ratio to the idle reference;
  3. ring-buffer write and read rates for a wrist RGB-D record and a state record;
  4. physics step time and render time per camera;
  5. lockstep grasp episodes: simulated seconds per wall second.
Nothing here is asserted: it prints figures.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")


def pct(xs: np.ndarray) -> tuple[float, float, float]:
    if xs.size == 0:
        return (float("nan"),) * 3
    return float(np.percentile(xs, 50)), float(np.percentile(xs, 99)), float(np.max(xs))


def row(name: str, xs: np.ndarray, scale: float = 1e3, ref: tuple[float, float, float] | None = None) -> str:
    p50, p99, mx = pct(xs)
    s = f"  {name:<34} n={xs.size:6d}  p50={p50 * scale:8.3f}  p99={p99 * scale:8.3f}  max={mx * scale:8.3f} ms"
    if ref is not None and ref[1] > 0:
        s += f"   p99 / idle p99 = {p99 / ref[1]:5.2f}"
    return s


async def idle_lateness(seconds: float, rate: float = 20.0) -> np.ndarray:
    period = 1.0 / rate
    start = time.monotonic() + period
    out = []
    k = 0
    while time.monotonic() < start + seconds:
        deadline = start + k * period
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        out.append(time.monotonic() - deadline)
        k += 1
    return np.array(out)


def make_torch_load() -> Any:
    import torch

    torch.set_num_threads(2)
    torch.manual_seed(0)
    ch = [16, 64, 128, 256]
    layers: list[torch.nn.Module] = []
    for a, b in itertools.pairwise(ch):
        layers += [torch.nn.Conv1d(a, b, 5, padding=2), torch.nn.GroupNorm(8, b), torch.nn.Mish()]
        layers += [torch.nn.Conv1d(b, b, 5, padding=2), torch.nn.GroupNorm(8, b), torch.nn.Mish()]
    for a, b in itertools.pairwise(ch[::-1]):
        layers += [torch.nn.Conv1d(a, b, 5, padding=2), torch.nn.GroupNorm(8, b), torch.nn.Mish()]
    net = torch.nn.Sequential(*layers).eval()
    x = torch.randn(1, 16, 16)

    def forward() -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            net(x)
        return time.perf_counter() - t0

    for _ in range(5):
        forward()
    return forward


class LoadedPolicy:
    """The scripted controller plus a policy-sized torch forward per prediction, run off the loop."""

    inline = False

    def __init__(self, inner: Any, forward: Any) -> None:
        self.inner = inner
        self.forward = forward
        self.name = f"{inner.name}+torch-load"
        self.forward_s: list[float] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def predict(self, obs: Any) -> Any:
        self.forward_s.append(self.forward())
        return self.inner.predict(obs)


async def service_under_load(seconds: float) -> dict[str, Any]:
    from vista_rt import app
    from vista_rt.config import Config
    from vista_rt.runtime.clock import RealClock
    from vista_rt.runtime.service import Episode
    from vista_rt.runtime.stats import StageTable
    from vista_rt.safety.guard import SafetyGuard
    from vista_rt.safety.watchdog import Watchdog
    from vista_rt.tasks.base import get_task

    cfg = Config.model_validate(
        {
            "runtime": {"time_mode": "realtime"},
            "recorder": {"enabled": False},
            "task": {"time_limit_s": seconds},
            "perception": {"mode": "oracle"},
            "policy": {"name": "expert"},
        }
    )
    forward = make_torch_load()
    clock = RealClock()
    stats = StageTable()
    task = get_task(cfg.task.name)
    async with app.open_hal(cfg, clock, task) as hal:
        world: Any = hal.extras["sim_world"]
        policy = LoadedPolicy(app.make_policy(cfg, hal, task), forward)
        perception = app.make_perception(cfg, hal)
        g = hal.gripper
        guard = SafetyGuard(cfg.safety, hal.arm.limits, g.width_range, g.max_speed, g.max_force)

        async def stopper(level: Any, reason: str) -> None:
            await hal.arm.stop()

        wd = Watchdog(cfg.runtime, guard, clock, stopper)
        world.reset(0)

        class KeepGoing:
            """Run the whole window even after the grasp finishes: restart the controller."""

            def start(self) -> None: ...

            def tick(self, now: float) -> None: ...

            def finish(self, chunk_done: bool, reason: str) -> Any:
                from vista_rt.runtime.service import EpisodeOutcome

                return EpisodeOutcome(chunk_done, reason)

        ep = Episode(cfg, hal, clock, policy, perception, guard, wd, stats, evaluator=KeepGoing())
        t0 = time.perf_counter()
        result = await ep.run()
        wall = time.perf_counter() - t0
    return {"stats": stats, "forward": np.array(policy.forward_s), "result": result, "wall": wall}


def ring_rates(n: int = 2000) -> list[str]:
    from hw.ring import RingBuffer

    out = []
    layouts: dict[str, dict[str, tuple[tuple[int, ...], type[np.generic]]]] = {
        "wrist RGB-D 424x240": {"color": ((240, 424, 3), np.uint8), "depth": ((240, 424), np.float32)},
        "arm state (4x6 + 4)": {
            "a": ((6,), np.float64),
            "b": ((6,), np.float64),
            "c": ((6,), np.float64),
            "d": ((6,), np.float64),
            "e": ((4,), np.float64),
        },
    }
    for name, fields in layouts.items():
        ring = RingBuffer(fields, 64)
        vals = {k: np.ones(s, d) for k, (s, d) in fields.items()}
        t0 = time.perf_counter()
        for i in range(n):
            ring.write(float(i), **vals)
        w = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(n):
            ring.latest()
        r_latest = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(n // 10):
            ring.last(8)
        r_last = (n // 10) / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for i in range(n):
            ring.nearest(float(i % 64) + 1900.3)
        r_near = n / (time.perf_counter() - t0)
        out.append(
            f"  {name:<22} write {w:9.0f}/s   latest {r_latest:9.0f}/s   "
            f"last(8) {r_last:8.0f}/s   nearest {r_near:9.0f}/s"
        )
    return out


def sim_costs(n: int = 200) -> list[str]:
    from hw.registry import BuildContext, build_hal
    from vista_rt.config import Config
    from vista_rt.runtime.clock import LockstepClock

    cfg = Config()
    clock = LockstepClock()
    hal = build_hal(BuildContext(config=cfg.hal, clock=clock, lockstep=True))
    world: Any = hal.extras["sim_world"]
    world.reset(0)
    steps = []
    dt = cfg.hal.sim.timestep
    for _ in range(n):
        t0 = time.perf_counter()
        world.step_until(world.time + dt)
        steps.append(time.perf_counter() - t0)
    out = [row(f"physics step ({dt * 1e3:.0f} ms)", np.array(steps))]
    for role in hal.cameras:
        world.render(role)  # warm-up: starts the render process and compiles the shaders
        times = []
        for _ in range(50):
            t0 = time.perf_counter()
            world.render(role)
            times.append(time.perf_counter() - t0)
        cam_cfg = cfg.hal.cameras.global_ if role == "global" else cfg.hal.cameras.wrist
        size = f"{cam_cfg.width}x{cam_cfg.height}" if cam_cfg is not None else ""
        out.append(row(f"render {role} RGB-D {size}", np.array(times)))
    world.close()
    return out


def lockstep_episodes(n: int, record: bool) -> list[str]:
    import tempfile

    from vista_rt.app import run_episodes
    from vista_rt.config import Config

    tmp = tempfile.mkdtemp(prefix="vista-rt-bench-")
    cfg = Config.model_validate(
        {
            "recorder": {"enabled": record, "out_dir": tmp},
            "episodes": n,
            "perception": {"mode": "oracle"},
            "policy": {"name": "expert"},
        }
    )
    summary = asyncio.run(run_episodes(cfg))
    out = []
    ratios = []
    for r in summary.results:
        ratio = r.sim_time_s / r.wall_time_s
        ratios.append(ratio)
        out.append(
            f"  episode {r.index}: {'success' if r.success else 'FAILED '}  {r.sim_time_s:5.2f} s sim in "
            f"{r.wall_time_s:5.2f} s wall = {ratio:4.1f}x real time"
        )
    out.append(f"  median {np.median(ratios):.1f}x real time over {n} episodes (goal >= 5x)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each timed window (s)")
    ap.add_argument("--episodes", type=int, default=6, help="lockstep grasp episodes to time")
    args = ap.parse_args()
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    print(f"vista-rt runtime benchmark  ({os.cpu_count()} CPUs, MUJOCO_GL={os.environ['MUJOCO_GL']})")
    idle = asyncio.run(idle_lateness(min(args.seconds, 10.0)))
    ref = pct(idle)
    print("\n1. reference: idle asyncio loop at 20 Hz, tick lateness")
    print(row("idle loop", idle))
    res = asyncio.run(service_under_load(args.seconds))
    stats = res["stats"]
    print(f"\n2. real-time service on the sim HAL for {res['wall']:.1f} s with a torch policy load")
    print(row("torch policy forward (2 threads)", res["forward"]))
    for name in stats.names():
        xs = stats.stage(name).samples()
        print(row(name, xs, ref=ref if name.startswith("lateness.") else None))
    print("\n3. ring buffers")
    for line in ring_rates():
        print(line)
    print("\n4. simulator")
    for line in sim_costs():
        print(line)
    for record in (False, True):
        print(f"\n5. lockstep grasp episodes, recording {'on (both cameras, every frame)' if record else 'off'}")
        for line in lockstep_episodes(args.episodes, record):
            print(line)


if __name__ == "__main__":
    main()
