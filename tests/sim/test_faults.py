"""Fault injection: each kind behaves as the real device failure it stands for."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest

from hw.errors import HalConfigError, HalConnectionError, HalTimeoutError, ProtectiveStopError
from hw.sim.faults import DeviceWorker, FaultBoard
from hw.types import SafetyMode

from ._support import Guard, build, hal_config, run


def test_camera_stop_and_freeze() -> None:
    hal, world, clock = build()

    async def main() -> None:
        g, w = hal.cameras["global"], hal.cameras["wrist"]
        await g.open()
        await w.open()
        try:
            await g.read(1.0)
            await w.read(1.0)
            world.inject("camera_stop", "global")
            clock.advance(0.05)
            with pytest.raises(HalTimeoutError):
                await g.read(0.2)
            f0 = await w.read(1.0)  # the other camera is fine
            world.inject("camera_freeze", "wrist")
            frames = []
            with world.lock:  # move the gripper so that a live image would change
                world.data.mocap_pos[world.mocap_id, 2] += 0.05
            for _ in range(3):
                clock.advance(0.05)
                frames.append(await w.read(1.0))
            seqs = [f.seq for f in frames]
            assert seqs == sorted(seqs) and len(set(seqs)) == 3 and seqs[0] > f0.seq
            assert len({f.t_device for f in frames}) == 3
            for f in frames:
                assert np.array_equal(f.color, f0.color) and np.array_equal(f.depth, f0.depth)
            world.clear_faults()
            clock.advance(0.05)
            live = await w.read(1.0)
            assert not np.array_equal(live.color, f0.color)
            await g.read(1.0)
        finally:
            await w.close()
            await g.close()

    run(main())


def test_arm_disconnect_freezes_the_controller_clock() -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            clock.advance(0.1)
            world.inject("arm_disconnect")
            a = await arm.read_state()
            clock.advance(0.2)
            b = await arm.read_state()
            assert not a.connected and not b.connected
            assert b.t_controller == a.t_controller
            with pytest.raises(HalConnectionError):
                await arm.servo(guard.servo((clock.t + 0.1, a.tcp_pose)))
            world.clear_faults()
            c = await arm.read_state()
            assert c.connected and c.t_controller > b.t_controller
            await arm.servo(guard.servo((clock.t + 0.1, c.tcp_pose)))
        finally:
            await arm.close()

    run(main())


def test_injected_protective_stop_is_a_real_one() -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            world.inject("arm_protective_stop")
            st = await arm.read_state()
            assert st.safety_mode == SafetyMode.PROTECTIVE_STOP
            with pytest.raises(ProtectiveStopError):
                await arm.servo(guard.servo((clock.t + 0.1, st.tcp_pose)))
            world.clear_faults()  # clearing faults does not unlatch a protective stop
            assert (await arm.read_state()).protective_stop
            await arm.clear_protective_stop()
            assert (await arm.read_state()).safety_mode == SafetyMode.NORMAL
        finally:
            await arm.close()

    run(main())


def _divergence_case(case: Callable[[Any, Any, Any], Awaitable[None]]) -> None:
    """Open the sim arm, let 0.1 s of clean physics pass, then run ``case(hal, world, clock)``."""
    hal, world, clock = build()

    async def main() -> None:
        await hal.arm.open()
        try:
            clock.advance(0.1)
            assert world.divergence is None
            await case(hal, world, clock)
        finally:
            await hal.arm.close()

    run(main())


def test_a_physics_blowup_is_detected_time_stays_continuous_and_the_arm_stops() -> None:
    async def case(hal: Any, world: Any, clock: Any) -> None:
        t0 = world.time
        world.inject("physics_blowup")
        clock.advance(0.05)
        div = world.divergence
        assert div is not None and div.warning == "bad qvel" and div.time == pytest.approx(t0, abs=0.003)
        assert 0 <= div.index < world.model.nv and div.joint  # the first DOF over the limit, named
        assert world.time >= t0 + 0.05 - 1e-9  # MuJoCo zeroed the time; the world restored it
        assert np.all(np.isfinite(world.data.qpos))
        st = await hal.arm.read_state()
        assert st.safety_mode == SafetyMode.PROTECTIVE_STOP
        assert "simulation diverged" in world.arm_ctl.stop_reason
        clock.advance(0.1)
        assert world.divergence is div  # the first divergence is kept
        world.reset(1)
        assert world.divergence is None  # a new episode starts clean
        clock.advance(0.1)
        assert world.divergence is None

    _divergence_case(case)


def test_gripper_timeout_raises_after_the_call_timeout() -> None:
    hal, world, _ = build()

    async def main() -> None:
        gr, guard = hal.gripper, Guard()
        await gr.open()
        try:
            world.inject("gripper_timeout")
            t0 = time.monotonic()
            with pytest.raises(HalTimeoutError):
                await gr.read_state()
            assert time.monotonic() - t0 >= 0.09
            with pytest.raises(HalTimeoutError):
                await gr.move(guard.grip(0.02))
            world.clear_faults()
            await gr.read_state()
        finally:
            await gr.close()

    run(main())


@pytest.mark.parametrize("target", ["arm", "wrist"])
def test_device_hang_never_blocks_the_event_loop(target: str) -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, cam = hal.arm, hal.cameras["wrist"]
        await arm.open()
        await cam.open()
        ticks = 0
        stop = asyncio.Event()

        async def ticker() -> None:
            nonlocal ticks
            while not stop.is_set():
                ticks += 1
                await asyncio.sleep(0.005)

        task = asyncio.create_task(ticker())
        try:
            await cam.read(1.0)
            clock.advance(0.05)
            world.inject("device_hang", target)
            call = arm.read_state() if target == "arm" else cam.read(0.1)
            t0 = time.monotonic()
            before = ticks
            with pytest.raises(HalTimeoutError):
                await call
            elapsed = time.monotonic() - t0
            limit = arm.call_timeout_s if target == "arm" else 0.1
            assert 0.8 * limit < elapsed < limit + 1.0
            assert ticks - before >= 5  # the loop kept running while the device hung
            if target == "arm":
                with pytest.raises(HalTimeoutError):  # its worker is still stuck
                    await arm.read_state()
            world.clear_faults()
            await asyncio.sleep(0.1)
            await arm.read_state()
            clock.advance(0.05)
            await cam.read(1.0)
        finally:
            stop.set()
            await task
            await cam.close()
            await arm.close()

    run(main())


def test_scheduled_faults_fire_after_each_reset() -> None:
    cfg = hal_config(sim={"faults": [{"kind": "arm_protective_stop", "at_s": 0.2}]})
    hal, world, clock = build(cfg)

    async def main() -> None:
        arm = hal.arm
        await arm.open()
        try:
            clock.advance(0.15)
            assert not (await arm.read_state()).protective_stop
            clock.advance(0.1)
            assert (await arm.read_state()).protective_stop
            world.reset()
            assert not (await arm.read_state()).protective_stop
            clock.advance(0.25)
            assert (await arm.read_state()).protective_stop
        finally:
            await arm.close()

    run(main())


def test_unknown_fault_is_refused() -> None:
    _, world, _ = build()
    with pytest.raises(HalConfigError):
        world.inject("camera_explode")
    with pytest.raises(HalConfigError):
        world.inject("device_hang", "toaster")
    world.close()


def test_lockstep_calls_run_inline_unless_a_hang_is_armed_or_a_call_is_queued() -> None:
    """A lockstep sim worker runs a call on the caller's thread when nothing is queued ahead
    of it and no hang is armed; otherwise the call goes to its thread (and times out there)."""
    board = FaultBoard()
    worker = DeviceWorker("arm", board, inline=True)

    async def main() -> None:
        me = threading.get_ident()
        assert await worker.call(threading.get_ident, 1.0, "probe") == me
        board.activate("device_hang", "arm", 0.0)
        with pytest.raises(HalTimeoutError):
            await worker.call(threading.get_ident, 0.2, "probe")
        board.clear()
        # the hung call is still finishing on the thread: the next call queues behind it
        assert await worker.call(threading.get_ident, 2.0, "probe") != me
        assert await worker.call(threading.get_ident, 2.0, "probe") == me

    try:
        run(main())
    finally:
        worker.close()
        board.close()


def test_an_object_flung_faster_than_physics_allows_marks_a_divergence_and_stops_the_arm() -> None:
    """A deep penetration resolved as an impulse (fingers closed onto a small box between them)
    throws the object tens of m/s: the world reports it as a divergence, as a blow-up."""
    from hw.sim.world import RUNAWAY, RUNAWAY_SPEED

    async def case(hal: Any, world: Any, clock: Any) -> None:
        assert world.object_bodies, "the default scene has a free object"
        b = next(iter(world.object_bodies.values()))
        dof = int(world.model.jnt_dofadr[world.model.body_jntadr[b]])
        with world.lock:  # just under the bound: physics, not a divergence
            world.data.qvel[dof : dof + 3] = (0.0, 0.6 * RUNAWAY_SPEED, 0.0)
        clock.advance(0.02)
        assert world.divergence is None
        st = await hal.arm.read_state()
        assert st.safety_mode == SafetyMode.NORMAL
        t0 = world.time
        with world.lock:
            world.data.qvel[dof : dof + 3] = (0.0, 0.0, 8.0 * RUNAWAY_SPEED)
        clock.advance(0.05)
        div = world.divergence
        assert div is not None and div.warning == RUNAWAY and div.index == dof and div.joint
        assert div.speed > RUNAWAY_SPEED and t0 <= div.time <= t0 + 0.011
        assert "runaway object" in div.describe()
        assert (await hal.arm.read_state()).safety_mode == SafetyMode.PROTECTIVE_STOP
        world.reset(1)
        clock.advance(0.1)
        assert world.divergence is None

    _divergence_case(case)
