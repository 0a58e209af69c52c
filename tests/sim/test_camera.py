"""SimCamera: intrinsics/extrinsics against the scene geometry, wrist view, lockstep timing, noise."""

from __future__ import annotations

import asyncio
import threading

import mujoco
import numpy as np
import pytest

from hw.errors import HalTimeoutError
from hw.sim.camera import SimCamera
from hw.types import Intrinsics

from ._support import build, hal_config, run


def _backproject(depth: np.ndarray, K: Intrinsics, T: np.ndarray, mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u].astype(np.float64)
    pts = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z, np.ones_like(z)])
    out: np.ndarray = (pts @ T.T)[:, :3]
    return out


def _geom_ids(model: mujoco.MjModel, prefix: str) -> list[int]:
    return [g for g in range(model.ngeom) if str(model.geom(g).name).startswith(prefix)]


def test_global_camera_depth_backprojects_onto_the_scene() -> None:
    hal, world, _ = build()

    async def main() -> None:
        cam = hal.cameras["global"]
        assert isinstance(cam, SimCamera)
        await cam.open()
        try:
            K, ext = cam.intrinsics, cam.extrinsics
            assert ext.parent == "base"
            assert K.fx == K.fy and (K.width, K.height) == (320, 240)
            frame = await cam.read(1.0)
            assert frame.color.shape == (240, 320, 3) and frame.color.dtype == np.uint8
            assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.float32
            assert frame.serial == "sim-global" == cam.serial
            seg = await cam.render_segmentation()
            m = world.model
            table = _backproject(frame.depth, K, ext.matrix, seg == m.geom("table").id)
            assert len(table) > 1000
            assert np.abs(table[:, 2] - world.config.sim.table_height).max() < 0.003
            obj = _backproject(frame.depth, K, ext.matrix, seg == m.geom("object").id)
            pose = world.object_pose()
            half = np.array([0.02, 0.02, 0.03])
            assert len(obj) > 50
            assert np.all(np.abs(obj - pose[:3]) <= half + 0.003)
        finally:
            await cam.close()

    run(main())


def test_wrist_camera_sees_both_inner_edges_where_they_are() -> None:
    hal, world, _ = build()

    async def main() -> None:
        cam = hal.cameras["wrist"]
        assert isinstance(cam, SimCamera)
        await cam.open()
        try:
            K, ext = cam.intrinsics, cam.extrinsics
            assert ext.parent == "gripper_root" and (K.width, K.height) == (424, 240)
            frame = await cam.read(1.0)
            seg = await cam.render_segmentation()
            m, g = world.model, world.geometry
            visible = {str(m.geom(i).name) for i in np.unique(seg) if i >= 0}
            n = g.n_links
            assert {f"left_edge_{k}" for k in range(n)} <= visible
            assert {f"right_edge_{k}" for k in range(n)} <= visible
            half_w = world.gripper_width() / 2
            for side, sign in (("left", -1.0), ("right", 1.0)):
                pts = _backproject(frame.depth, K, ext.matrix, np.isin(seg, _geom_ids(m, f"{side}_edge_")))
                assert len(pts) > 200
                x_in = sign * half_w  # inner face
                x_out = sign * (half_w + g.link_thickness)
                lo, hi = min(x_in, x_out) - 0.003, max(x_in, x_out) + 0.003
                assert np.all((pts[:, 0] > lo) & (pts[:, 0] < hi))
                assert np.all((pts[:, 1] > -0.003) & (pts[:, 1] < g.finger_length + 0.003))
                assert np.all(np.abs(pts[:, 2]) < g.finger_width / 2 + 0.003)
        finally:
            await cam.close()

    run(main())


def test_lockstep_frames_are_due_at_fps_in_sim_time() -> None:
    hal, _, clock = build()

    async def main() -> None:
        cam = hal.cameras["global"]
        await cam.open()
        try:
            f0 = await cam.read(1.0)
            with pytest.raises(HalTimeoutError, match="no new frame is due"):
                await cam.read(1.0)
            clock.advance(1.0 / cam.rate_hz)
            f1 = await cam.read(1.0)
            assert f1.seq == f0.seq + 1
            assert f1.t_device - f0.t_device == pytest.approx(1.0 / cam.rate_hz, abs=1e-6)
            assert f1.t_host == pytest.approx(clock.t)
            clock.advance(3.0 / cam.rate_hz)  # two frames pass unread
            await cam.read(1.0)
            assert cam.dropped_frames == 2
        finally:
            await cam.close()

    run(main())


def test_depth_noise_holes_and_dropped_frames() -> None:
    cfg = hal_config(
        cameras={
            "global": {"backend": "sim", "depth_noise_std": 0.01, "depth_hole_fraction": 0.2},
            "wrist": {"backend": "sim", "width": 424, "height": 240, "drop_probability": 1.0},
        }
    )
    hal, _, clock = build(cfg)

    async def main() -> None:
        cam, wrist = hal.cameras["global"], hal.cameras["wrist"]
        await cam.open()
        await wrist.open()
        try:
            with pytest.raises(HalTimeoutError, match="dropped"):
                await wrist.read(1.0)
            assert wrist.dropped_frames == 1
            a = await cam.read(1.0)
            clock.advance(1.0 / cam.rate_hz)
            b = await cam.read(1.0)
            for f in (a, b):
                holes = float(np.mean(f.depth == 0))
                assert 0.1 < holes < 0.35
            both = (a.depth > 0) & (b.depth > 0)
            diff = (a.depth - b.depth)[both] / (a.depth[both] ** 2)
            assert float(np.std(diff)) == pytest.approx(0.01 * np.sqrt(2), rel=0.2)  # sigma = k * z^2
        finally:
            await wrist.close()
            await cam.close()

    run(main())


def test_every_camera_draws_on_the_worlds_one_gl_thread_in_exposure_order() -> None:
    hal, world, clock = build(hal_config(sim={"renderer": "thread"}))
    order: list[tuple[str, str]] = []

    async def main() -> None:
        cams = [hal.cameras["global"], hal.cameras["wrist"]]
        for cam in cams:
            await cam.open()
        try:
            for cam in cams:
                r = cam._renderer  # type: ignore[attr-defined]
                draw = r._draw

                def traced(draw: object = draw, role: str = cam.name) -> object:
                    order.append((role, threading.current_thread().name))
                    return draw()  # type: ignore[operator]

                r._draw = traced
            clock.advance(0.05)
            # the wrist is exposed first this time: it is drawn first
            frames = await asyncio.gather(cams[1].read(2.0), cams[0].read(2.0))
            assert all(f.color.std() > 5 for f in frames)
        finally:
            for cam in cams:
                await cam.close()

    try:
        run(main())
    finally:
        world.close()
    assert [role for role, _ in order] == ["wrist", "global"]
    assert len({thread for _, thread in order}) == 1 and order[0][1].startswith("sim-gl")


@pytest.mark.parametrize("renderer", ["thread", "process"])
def test_a_world_closed_before_its_cameras_is_no_error_when_they_close(renderer: str) -> None:
    hal, world, clock = build(hal_config(sim={"renderer": renderer}))

    async def main() -> None:
        cam = hal.cameras["wrist"]
        await cam.open()
        clock.advance(0.05)
        await cam.read(2.0)
        view = getattr(cam._renderer, "view", None)  # type: ignore[attr-defined]
        world.close()
        if view is not None:  # the thread renderer's GL view went with the world
            assert view.closed
        await cam.close()

    run(main())
