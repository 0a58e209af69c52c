"""SimWorld: lockstep determinism, real-time mode, episode reset, scene elements, frames."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from hw.config import HalConfig
from hw.errors import HalError, HalTimeoutError
from hw.interp import pose_to_matrix
from hw.registry import BuildContext, build_hal
from hw.sim import SceneElement, SimWorld
from hw.sim.world import world_from_context

from ._support import Guard, build, hal_config, run


class _Monotonic:
    def now(self) -> float:
        return time.monotonic()


def _episode(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cfg = hal_config(sim={"object": {"position_noise": 0.01}})
    hal, world, clock = build(cfg, seed=seed)

    async def main() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        guard = Guard()
        await hal.arm.open()
        await hal.gripper.open()
        cam = hal.cameras["wrist"]
        await cam.open()
        try:
            s0 = await hal.arm.read_state()
            down = s0.tcp_pose.copy()
            down[2] = 0.012
            await hal.arm.servo(guard.servo((clock.t + 0.5, down)))
            for _ in range(12):
                clock.advance(0.05)
            await hal.gripper.move(guard.grip(0.0, force=15.0))
            for _ in range(10):
                clock.advance(0.05)
            frame = await cam.read(1.0)
            return world.data.qpos.copy(), world.data.qvel.copy(), frame.depth
        finally:
            await cam.close()
            await hal.gripper.close()
            await hal.arm.close()

    return run(main())


def test_lockstep_runs_are_deterministic_per_seed() -> None:
    a, b, c = _episode(5), _episode(5), _episode(6)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    assert not np.array_equal(a[0], c[0])  # another seed places the object elsewhere


def test_realtime_world_advances_with_wall_time() -> None:
    ctx = BuildContext(config=HalConfig(), clock=_Monotonic(), lockstep=False, seed=0)
    hal = build_hal(ctx)
    world = world_from_context(ctx)

    async def main() -> None:
        arm, cam = hal.arm, hal.cameras["global"]
        await arm.open()
        await cam.open()
        try:
            with pytest.raises(HalError):
                world.step_until(1.0)
            t0, s0 = time.monotonic(), world.time
            a = await arm.read_state()
            frames = [await cam.read(1.0) for _ in range(4)]
            await asyncio.sleep(0.3)
            b = await arm.read_state()
            wall = time.monotonic() - t0
            sim = world.time - s0
            assert sim == pytest.approx(wall, abs=0.08)
            assert b.t_controller - a.t_controller == pytest.approx(wall, abs=0.08)
            assert b.t_host - a.t_host == pytest.approx(wall, abs=0.05)
            seqs = [f.seq for f in frames]
            assert seqs == sorted(seqs) and len(set(seqs)) == 4
            gaps = np.diff([f.t_device for f in frames])
            assert np.all(gaps > 0.5 / cam.rate_hz)
            world.inject("camera_stop", "global")
            t1 = time.monotonic()
            with pytest.raises(HalTimeoutError):
                await cam.read(0.2)
            assert time.monotonic() - t1 >= 0.19
        finally:
            await cam.close()
            await arm.close()
        assert world.closed

    run(main())


def test_reset_restores_the_episode_start() -> None:
    hal, world, clock = build()

    async def main() -> None:
        guard = Guard()
        await hal.arm.open()
        await hal.gripper.open()
        try:
            s0 = await hal.arm.read_state()
            obj0 = world.object_pose()
            p = s0.tcp_pose.copy()
            p[1] += 0.05
            await hal.arm.servo(guard.servo((clock.t + 0.3, p)))
            await hal.gripper.move(guard.grip(0.03))
            with world.lock:
                world.data.qpos[world.model.jnt_qposadr[world.model.joint("object_free").id]] += 0.1
            clock.advance(0.5)
            t = world.time
            world.reset()
            assert world.time == pytest.approx(t)  # sim time keeps running forward
            st = await hal.arm.read_state()
            np.testing.assert_allclose(st.tcp_pose[:3], s0.tcp_pose[:3], atol=1e-6)
            assert (await hal.gripper.read_state()).width == pytest.approx(hal.gripper.width_range[1], abs=1e-6)
            np.testing.assert_allclose(world.object_pose(), obj0, atol=1e-9)
            clock.advance(0.3)  # and stays there (no stale waypoint resumes)
            st = await hal.arm.read_state()
            np.testing.assert_allclose(st.tcp_pose[:3], s0.tcp_pose[:3], atol=5e-4)
        finally:
            await hal.gripper.close()
            await hal.arm.close()

    run(main())


def test_frames_and_ground_truth_agree_with_the_reported_tcp() -> None:
    hal, world, _ = build()

    async def main() -> None:
        await hal.arm.open()
        try:
            st = await hal.arm.read_state()
            T_tcp = pose_to_matrix(st.tcp_pose)
            np.testing.assert_allclose(world.T_base_groot(), T_tcp @ world.T_tcp_groot, atol=1e-6)
            gt = world.edge_ground_truth()
            n = world.geometry.n_links + 1
            assert gt.left.shape == gt.right.shape == (n, 3)
            # +x from the left finger to the right one, +y root to tip
            assert np.all(gt.left[:, 0] < 0) and np.all(gt.right[:, 0] > 0)
            assert np.all(np.diff(gt.left[:, 1]) > 0)
            assert gt.width == pytest.approx(gt.right[0, 0] - gt.left[0, 0], abs=1e-9)
            assert "object" in gt.object_poses and gt.object_poses["object"].shape == (7,)
            np.testing.assert_allclose(world.tcp_external_force(), np.zeros(6))
        finally:
            await hal.arm.close()

    run(main())


def test_scene_elements_compose_with_hooks() -> None:
    calls = {"step": 0, "reset": 0}

    def on_step(world: SimWorld) -> None:
        calls["step"] += 1

    def reset(world: SimWorld, rng: np.random.Generator) -> None:
        calls["reset"] += 1

    element = SceneElement(
        name="bottle",
        worldbody='<body name="bottle" pos="0.1 -0.3 0.05"><freejoint/>'
        '<geom name="bottle" type="cylinder" size="0.03 0.05" mass="0.2"/></body>',
        on_step=on_step,
        reset=reset,
    )
    clock_ctx = BuildContext(config=HalConfig(), clock=_Monotonic(), lockstep=True)
    clock_ctx.shared["sim_elements"] = [element]
    world = world_from_context(clock_ctx)
    try:
        assert "bottle" in world.object_bodies and "object" not in world.object_bodies
        assert calls["reset"] == 1
        world.step(10)
        assert calls["step"] == 10
        world.reset(seed=3)
        assert calls["reset"] == 2
        assert world.model.geom("left_edge_0").id >= 0
    finally:
        world.close()


def test_direct_render_and_tool_geometry() -> None:
    _, world, _ = build()
    try:
        color, depth = world.render("wrist")
        assert color.shape == (240, 424, 3) and depth.shape == (240, 424) and depth.max() > 0
        seg = world.render_segmentation("global")
        assert seg.shape == (240, 320) and world.model.geom("object").id in seg
        assert world.tcp_to_fingertip() == pytest.approx(0.0)
        with pytest.raises(HalError):
            world.render("side")
    finally:
        world.close()
