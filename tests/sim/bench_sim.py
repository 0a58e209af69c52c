"""Benchmark of the simulated HAL (prints figures, asserts nothing).

    MUJOCO_GL=egl .venv/bin/python -m tests.sim.bench_sim

Per physics step (arm holding / arm moving), per-camera read (render + depth model + thread
hop) and a lockstep grasp episode at 20 Hz ticks with both cameras, arm and gripper state
read every tick.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time

import numpy as np
import structlog

os.environ.setdefault("MUJOCO_GL", "egl")

from ._support import Guard, build


def _ms(values: list[float]) -> str:
    a = np.asarray(values) * 1e3
    return f"p50 {np.percentile(a, 50):6.3f} ms  p99 {np.percentile(a, 99):6.3f} ms"


async def main() -> None:
    hal, world, clock = build()
    guard = Guard()
    for dev in hal.devices():
        await dev.open()
    try:
        tick = 0.05
        idle: list[float] = []
        for _ in range(40):
            t0 = time.perf_counter()
            clock.advance(tick)
            idle.append(time.perf_counter() - t0)
        steps = round(tick / world.timestep)
        s0 = await hal.arm.read_state()
        far = s0.tcp_pose.copy()
        far[2] = 0.05
        await hal.arm.servo(guard.servo((clock.t + 2.0, far)))
        moving: list[float] = []
        for _ in range(40):
            t0 = time.perf_counter()
            clock.advance(tick)
            moving.append(time.perf_counter() - t0)
        ctl = hal.arm.controller  # type: ignore[attr-defined]
        interp: list[float] = []
        for _ in range(200):
            t0 = time.perf_counter()
            ctl.rate.step(ctl.interp.sample(clock.t + 0.5))
            interp.append(time.perf_counter() - t0)
        print(f"physics per step, arm holding : {np.median(idle) / steps * 1e6:7.1f} us  (timestep {world.timestep})")
        print(f"physics per step, arm moving  : {np.median(moving) / steps * 1e6:7.1f} us")
        print(f"physics per 50 ms tick, holding: {_ms(idle)}")
        print(f"physics per 50 ms tick, moving : {_ms(moving)}")
        print(f"hw.interp sample + RateLimiter.step (125 Hz, 6.25 per tick): {_ms(interp)}")
        reads: dict[str, list[float]] = {role: [] for role in hal.cameras}
        for _ in range(40):
            clock.advance(tick)
            for role, cam in hal.cameras.items():
                t0 = time.perf_counter()
                await cam.read(1.0)
                reads[role].append(time.perf_counter() - t0)
        for role, cam in hal.cameras.items():
            K = cam.intrinsics
            print(f"camera {role:6s} {K.width}x{K.height} read (render+depth+hop): {_ms(reads[role])}")

        # lockstep grasp episode: approach, close, lift, hold (4 s of sim time)
        world.reset(seed=1)
        ticks: list[float] = []
        cpu0 = time.process_time()
        t_wall = time.perf_counter()
        s0 = await hal.arm.read_state()
        down = s0.tcp_pose.copy()
        down[2] = world.config.sim.table_height + 0.012
        up = down.copy()
        up[2] += 0.12
        await hal.arm.servo(guard.servo((clock.t + 0.8, down)))
        for k in range(80):
            t0 = time.perf_counter()
            clock.advance(tick)
            await hal.arm.read_state()
            await hal.gripper.read_state()
            for cam in hal.cameras.values():
                await cam.read(1.0)
            if k == 20:
                await hal.gripper.move(guard.grip(0.0, speed=0.1, force=15.0))
            if k == 40:
                await hal.arm.servo(guard.servo((clock.t + 1.0, up)))
            ticks.append(time.perf_counter() - t0)
        wall = time.perf_counter() - t_wall
        cpu = time.process_time() - cpu0
        lifted = world.object_pose()[2] - world.config.sim.object.height / 2
        print(f"grasp episode tick (physics + 2 cameras + states): {_ms(ticks)}; CPU {cpu / 80 * 1e3:.2f} ms/tick")
        print(f"grasp episode: 4.0 s sim in {wall:.3f} s wall = {4.0 / wall:.1f}x real time; lifted {lifted:.3f} m")
    finally:
        for dev in hal.devices():
            await dev.close()


if __name__ == "__main__":
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    asyncio.run(main())
