"""The sim cameras' render process (``hal.sim.renderer: process``, the default) draws exactly
what the in-process GL renderer draws, follows every change a run or a tool makes to the
picture (poses, colours, lights, textures), and fails loudly when its child is gone."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import asyncio
from pathlib import Path

import mujoco
import numpy as np
import pytest

from hw.config import HalConfig
from hw.errors import HalConnectionError
from hw.sim.camera import _FrameRenderer, make_renderer
from hw.sim.render_process import ProcessRenderer
from hw.sim.world import SimWorld
from vista_rt.config import Config
from vista_rt.configio import ConfigError, load_config
from vista_rt.tasks.base import get_task
from vista_rt.tasks.calligraphy import CalligraphyOptions, CalligraphyScene

from ._support import build, run


def _world_for(task: str) -> SimWorld:
    cfg = Config.model_validate({"task": {"name": task}})
    return SimWorld(cfg.hal, _NowZero(), True, 3, get_task(task).scene_elements(cfg))


def _cam(world: SimWorld, role: str) -> tuple[int, int, int]:
    cfg = world.config.cameras.global_ if role == "global" else world.config.cameras.wrist
    assert cfg is not None
    cam_id = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_CAMERA, role))
    return cam_id, cfg.width, cfg.height


def _both(world: SimWorld, role: str) -> tuple[ProcessRenderer, _FrameRenderer]:
    cam_id, w, h = _cam(world, role)
    return ProcessRenderer(world, cam_id, w, h), _FrameRenderer(world, cam_id, w, h)


def _assert_same(proc: ProcessRenderer, local: _FrameRenderer, world: SimWorld) -> np.ndarray:
    with world.lock:
        proc.snapshot()
        local.snapshot()
    c1, d1 = proc.render()
    c2, d2 = local.render()
    assert np.array_equal(c1, c2)
    assert np.array_equal(d1, d2)
    assert np.array_equal(proc.segmentation(), local.segmentation())
    return c1


@pytest.mark.parametrize("task", ["grasping", "cap-unscrewing", "calligraphy"])
def test_process_frames_equal_in_process_frames_on_every_task_scene(task: str) -> None:
    world = _world_for(task)
    try:
        world.reset(3)
        world.step(150)
        for role in ("global", "wrist"):
            proc, local = _both(world, role)
            try:
                first = _assert_same(proc, local, world)
                assert first.std() > 5  # a real picture, not a blank frame
            finally:
                proc.close()
                local.close()
    finally:
        world.close()


def test_process_renderer_follows_poses_colours_lights_and_textures() -> None:
    scene = CalligraphyScene(["brush-10mm-25mm@h2"], CalligraphyOptions())
    world = SimWorld(HalConfig(), _NowZero(), True, 1, [scene.element()])
    try:
        world.reset(1)
        proc, local = _both(world, "global")
        try:
            before = _assert_same(proc, local, world)
            # the arm moves (poses), a tool recolours the scene and changes the lights
            m = world.model
            with world.lock:
                world.data.mocap_pos[world.mocap_id] += np.array([0.03, 0.02, -0.02])
                world.step(100)
                m.geom_rgba[:, :3] = 1.0 - m.geom_rgba[:, :3]
                m.mat_rgba[:, :3] = 0.2
                m.light_diffuse[:] = 0.9
                m.vis.headlight.ambient[:] = 0.5
            recoloured = _assert_same(proc, local, world)
            assert np.abs(recoloured.astype(int) - before.astype(int)).mean() > 5
            # ink on the paper: a texture upload mid-episode
            cx, cy = scene.paper.geometry.center_xy
            scene.paper.stamp((cx - 0.04, cy), 0.006, (cx + 0.04, cy), 0.006)
            world.step(60)
            inked = _assert_same(proc, local, world)
            assert not np.array_equal(inked, recoloured)
        finally:
            proc.close()
            local.close()
    finally:
        world.close()


def test_a_dead_render_process_is_a_connection_error_and_close_is_idempotent() -> None:
    world = _world_for("grasping")
    try:
        cam_id, w, h = _cam(world, "wrist")
        proc = ProcessRenderer(world, cam_id, w, h)
        pid = proc.pid
        assert pid is not None
        # the shared block's name is gone once both sides mapped it
        assert not Path(proc._path).exists()
        with world.lock:
            proc.snapshot()
        proc.render()
        os.kill(pid, 9)
        with pytest.raises(HalConnectionError, match="render process"):
            proc.render()
        proc.close()
        proc.close()
    finally:
        world.close()


def test_camera_on_a_killed_render_process_reports_a_device_error() -> None:
    """A camera whose render child died raises a HalError from ``read`` (the runtime turns
    that into a STOP), it does not hang."""
    hal, world, clock = build()

    async def go() -> None:
        cam = hal.cameras["wrist"]
        async with cam:
            clock.advance(0.05)
            await cam.read(timeout=2.0)
            r = cam._renderer  # type: ignore[attr-defined]
            assert isinstance(r, ProcessRenderer) and r.pid is not None
            os.kill(r.pid, 9)
            clock.advance(0.05)
            with pytest.raises(HalConnectionError):
                await asyncio.wait_for(cam.read(timeout=2.0), 5.0)

    try:
        run(go())
    finally:
        world.close()


def test_renderer_setting_selects_the_backend_and_is_validated() -> None:
    world = SimWorld(HalConfig.model_validate({"sim": {"renderer": "thread"}}), _NowZero(), True, 0, [])
    try:
        cam_id, w, h = _cam(world, "global")
        r = make_renderer(world, cam_id, w, h)
        assert type(r) is _FrameRenderer
        r.close()
    finally:
        world.close()
    with pytest.raises(ConfigError, match=r"hal\.sim\.renderer"):
        load_config(None, ["hal.sim.renderer=gpu"])


class _NowZero:
    def now(self) -> float:
        return 0.0


def test_every_camera_of_a_world_shares_one_render_process_drawing_in_exposure_order() -> None:
    world = _world_for("grasping")
    try:
        world.reset(0)
        g = ProcessRenderer(world, *_cam(world, "global"))
        w = ProcessRenderer(world, *_cam(world, "wrist"))
        try:
            assert g.pid == w.pid
            with world.lock:
                w.snapshot()
                g.snapshot()
            first, second = w._in_flight, g._in_flight
            assert first is not None and second is not None
            second.result(10.0)
            assert first.done()  # answered in the order the frames were exposed
            assert w.render()[0].std() > 5 and g.render()[0].std() > 5
        finally:
            g.close()
            w.close()
        # a dead render process is replaced for the next camera that opens
        pid = g.pid
        assert pid is not None
        os.kill(pid, 9)
        g.server._proc.wait(5.0)  # gone
        again = ProcessRenderer(world, *_cam(world, "wrist"))
        try:
            assert again.pid != pid
            with world.lock:
                again.snapshot()
            assert again.render()[0].std() > 5
        finally:
            again.close()
    finally:
        world.close()
