"""TactileCamera: the simulated visuo-tactile pad (flat without contact, blobs that follow the
contact and grow with the force, the sim cameras' frame timing, config)."""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np
import pytest

from hw.config import HalConfig, SimTactileConfig
from hw.errors import HalConfigError, HalTimeoutError
from hw.registry import BuildContext, build_hal
from hw.sim.camera import SimCamera
from hw.sim.scene import GripperGeometry
from hw.sim.tactile import BACKGROUND, PadLayout, PadPatches, TactileCamera, render_pad
from hw.sim.world import SimWorld, world_from_context
from hw.types import RGBDFrame

from ._support import Guard, build, hal_config, run

GEOMETRY = GripperGeometry(n_links=8, finger_length=0.08)


def _tactile_hal(seed: int = 0, **tactile: Any) -> tuple[Any, SimWorld, Any, HalConfig]:
    obj = tactile.pop("object", {})
    cfg = hal_config(cameras={"tactile": {"backend": "sim", **tactile}}, sim={"object": obj})
    hal, world, clock = build(cfg, seed=seed)
    return hal, world, clock, cfg


def _deviation(frame: RGBDFrame) -> np.ndarray:
    return np.abs(frame.color.astype(np.float64) - np.asarray(BACKGROUND)).sum(axis=2)


def _centroids(layout: PadLayout, depth: np.ndarray, window: int = 6) -> list[tuple[float, float]]:
    """Indentation-weighted (row, column), in full-image pixels, of the deepest blob of each
    pad (within ``window`` pixels of the pad's deepest point)."""
    out = []
    rows, cols = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    for i in range(len(layout.sides)):
        sl = np.s_[:, i * layout.cols : (i + 1) * layout.cols]
        d, r, c = depth[sl].astype(np.float64), rows[sl], cols[sl]
        assert d.max() > 0, f"pad {layout.sides[i]} is not pressed"
        r0, c0 = np.unravel_index(int(np.argmax(d)), d.shape)
        w = np.where((np.abs(r - r[r0, c0]) <= window) & (np.abs(c - c[r0, c0]) <= window), d, 0.0)
        out.append((float((r * w).sum() / w.sum()), float((c * w).sum() / w.sum())))
    return out


# ----------------------------------------------------------------------------- the pad model


def test_a_point_load_indents_the_gel_by_force_over_stiffness_where_it_presses() -> None:
    cfg = SimTactileConfig()
    lay = PadLayout.from_config(cfg, GEOMETRY)
    assert (lay.rows, lay.width, lay.sides) == (64, 64, ("left", "right"))
    color, depth = render_pad(lay, PadPatches.empty(), cfg)
    assert np.array_equal(color, np.broadcast_to(np.asarray(BACKGROUND, dtype=np.uint8), (64, 64, 3)))
    assert not depth.any()
    s, c = 0.050, 0.004
    peaks = []
    for force in (0.5, 1.0, 2.0, 4.0):
        color, depth = render_pad(lay, PadPatches.points([0], [s], [c], [force]), cfg)
        assert color.dtype == np.uint8 and depth.dtype == np.float32
        want = cfg.max_indentation * -np.expm1(-force / cfg.stiffness / cfg.max_indentation)
        assert depth.max() == pytest.approx(want, rel=0.1)  # pixel centres sit off the load point
        row, col = np.unravel_index(int(np.argmax(depth)), depth.shape)
        r_want, c_want = lay.pixel_of("left", s, c)
        assert abs(row - r_want) <= 1 and abs(col - c_want) <= 1
        assert col < lay.cols and not depth[:, lay.cols :].any()  # the left pad only
        peaks.append((float(depth.max()), float(np.abs(color.astype(float) - BACKGROUND).sum())))
    assert all(b[0] > a[0] and b[1] > a[1] for a, b in itertools.pairwise(peaks))
    # the right pad's view mirrors the left one's across the finger
    _, d_left = render_pad(lay, PadPatches.points([0], [s], [c], [1.0]), cfg)
    _, d_right = render_pad(lay, PadPatches.points([1], [s], [c], [1.0]), cfg)
    assert np.allclose(d_right[:, lay.cols :], d_left[:, : lay.cols][:, ::-1], atol=1e-7)


def test_a_face_contact_patch_spreads_its_force() -> None:
    cfg = SimTactileConfig(fingers="left", width=32, height=64)
    lay = PadLayout.from_config(cfg, GEOMETRY)
    point = PadPatches.points([0], [0.04], [0.0], [4.0])
    patch = PadPatches(
        np.array([0]), np.array([0.03]), np.array([0.05]), np.array([-0.011]), np.array([0.011]), np.array([4.0])
    )
    _, d_point = render_pad(lay, point, cfg)
    _, d_patch = render_pad(lay, patch, cfg)
    assert d_patch.max() < 0.3 * d_point.max()  # the same force over a larger area presses less deep
    pressed = d_patch > 0.5 * d_patch.max()
    rows = np.flatnonzero(pressed.any(axis=1))
    s_rows = lay.row_s()[rows]
    assert s_rows.min() == pytest.approx(0.03, abs=2 * lay.row_pitch)
    assert s_rows.max() == pytest.approx(0.05, abs=2 * lay.row_pitch)


# ----------------------------------------------------------------------------- in the sim world


def test_no_contact_is_flat_and_bending_the_finger_alone_does_not_light_it() -> None:
    hal, world, clock, _ = _tactile_hal(read_noise=False)

    async def main() -> None:
        cam = hal.cameras["tactile"]
        assert isinstance(cam, TactileCamera)
        await cam.open()
        try:
            flat = np.broadcast_to(np.asarray(BACKGROUND, dtype=np.uint8), (64, 64, 3))
            f0 = await cam.read(1.0)
            assert np.array_equal(f0.color, flat) and not f0.depth.any()
            # push the left finger's 6th link inward: the fin-ray bends, nothing touches the pad
            bid = world.link_bodies["left"][5]
            g_x = world.T_base_groot()[:3, 0]
            with world.lock:
                world.data.xfrc_applied[bid, :3] = 3.0 * g_x
            clock.advance(0.3)
            gt = world.edge_ground_truth()
            with world.lock:
                world.data.xfrc_applied[bid, :3] = 0.0
            assert not gt.in_contact
            assert float(np.abs(gt.left - gt.left_rest)[:, 0].max()) > 1e-3
            f1 = await cam.read(1.0)
            assert f1.seq > f0.seq
            assert np.array_equal(f1.color, flat) and not f1.depth.any()
        finally:
            await cam.close()

    run(main())


def test_read_noise_keeps_a_flat_pad_within_one_level_but_never_frozen() -> None:
    hal, _, clock, _ = _tactile_hal(seed=3)

    async def main() -> None:
        cam = hal.cameras["tactile"]
        await cam.open()
        try:
            frames = []
            for _ in range(3):
                frames.append(await cam.read(1.0))
                clock.advance(1.0 / cam.rate_hz)
            for f in frames:
                assert _deviation(f).max() <= 3  # +-1 LSB per channel
            assert not np.array_equal(frames[0].color, frames[1].color)
        finally:
            await cam.close()
        return [f.color for f in frames]

    a = run(main())
    hal, _, clock, _ = _tactile_hal(seed=3)
    b = run(main())
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))  # seeded: deterministic


async def _grasp(hal: Any, world: SimWorld, clock: Any, force: float, dz: float, dy: float = 0.0) -> RGBDFrame:
    """Open, put the fingertips ``dz`` above the table (``dy`` along base y = G's z) and squeeze."""
    arm, gr, cam, guard = hal.arm, hal.gripper, hal.cameras["tactile"], Guard()
    await gr.move(guard.grip(gr.width_range[1], speed=0.1, force=20.0))
    clock.advance(0.5)
    pose = (await arm.read_state()).tcp_pose.copy()
    pose[1] = world.config.sim.object.position[1] + dy
    pose[2] = world.config.sim.table_height + dz
    await arm.servo(guard.servo((clock.t + 0.5, pose)))
    clock.advance(0.7)
    await gr.move(guard.grip(0.0, speed=0.1, force=force))
    clock.advance(0.8)
    await cam.read(1.0)  # frames passed unread while the gripper closed: take the due one first
    clock.advance(1.0 / cam.rate_hz)
    frame: RGBDFrame = await cam.read(1.0)
    return frame


def test_squeezing_the_box_presses_a_band_that_follows_the_contact_and_grows_with_force() -> None:
    hal, world, clock, _ = _tactile_hal(read_noise=False)

    async def main() -> None:
        await hal.arm.open()
        await hal.gripper.open()
        cam = hal.cameras["tactile"]
        await cam.open()
        try:
            lay = cam.layout
            soft = await _grasp(hal, world, clock, force=5.0, dz=0.012)
            hard = await _grasp(hal, world, clock, force=20.0, dz=0.012)
            assert 0 < soft.depth.max() < hard.depth.max()
            assert 0 < _deviation(soft).sum() < _deviation(hard).sum()
            high = await _grasp(hal, world, clock, force=20.0, dz=0.030)
            # the box's top edge presses where it meets the inner face: s = root height - box top
            top = world.config.sim.table_height + world.config.sim.object.height
            for frame, dz in ((hard, 0.012), (high, 0.030)):
                s_edge = (world.config.sim.table_height + dz + GEOMETRY.finger_length) - top
                row_edge, _ = lay.pixel_of("left", s_edge, 0.0)
                (r_left, c_left), (r_right, c_right) = _centroids(lay, frame.depth)
                assert r_left == pytest.approx(row_edge, abs=3) and r_right == pytest.approx(row_edge, abs=3)
                # the box is wider than the finger: the band spans the pad's width, centred
                assert c_left == pytest.approx((lay.cols - 1) / 2, abs=1) and c_right == pytest.approx(
                    lay.cols + (lay.cols - 1) / 2, abs=1
                )
            assert _centroids(lay, high.depth)[0][0] - _centroids(lay, hard.depth)[0][0] > 10
        finally:
            await cam.close()
            await hal.gripper.close()
            await hal.arm.close()

    run(main())


def _contact_z(world: SimWorld, side: str) -> float:
    """G z of the strongest contact on a finger's pad geoms (from the physics, not the sensor)."""
    con = world.gripper_contacts()
    on_pad = np.isin(con.geom, world.edge_geoms[side])
    assert on_pad.any()
    T = world.T_base_groot()
    p = con.pos[on_pad][int(np.argmax(con.normal_force[on_pad]))]
    return float((p - T[:3, 3]) @ T[:3, 2])


def test_a_cylinder_off_centre_presses_a_blob_across_the_pad_where_it_touches() -> None:
    hal, world, clock, _ = _tactile_hal(read_noise=False, object={"shape": "cylinder"})

    async def main() -> None:
        await hal.arm.open()
        await hal.gripper.open()
        cam = hal.cameras["tactile"]
        await cam.open()
        try:
            lay = cam.layout
            cols = {}
            for dy in (0.005, -0.005):
                frame = await _grasp(hal, world, clock, force=15.0, dz=0.012, dy=dy)
                (_, c_left), (_, c_right) = _centroids(lay, frame.depth)
                for side, c_img in (("left", c_left), ("right", c_right)):
                    assert c_img == pytest.approx(lay.pixel_of(side, 0.04, _contact_z(world, side))[1], abs=1.5)
                cols[dy] = (c_left, c_right)
            # moving the gripper along +z moves the contact toward -z: left pad columns up, right down
            assert cols[0.005][0] - cols[-0.005][0] > 8 and cols[-0.005][1] - cols[0.005][1] > 8
        finally:
            await cam.close()
            await hal.gripper.close()
            await hal.arm.close()

    run(main())


# ----------------------------------------------------------------------------- a camera like the others


def test_lockstep_frames_are_due_at_fps_with_the_sim_cameras_timing() -> None:
    hal, world, clock, _ = _tactile_hal(fps=50.0, width=32, height=48, fingers="right")

    async def main() -> None:
        cam = hal.cameras["tactile"]
        assert isinstance(cam, TactileCamera) and cam.rate_hz == 50.0
        K, ext = cam.intrinsics, cam.extrinsics
        assert (K.width, K.height) == (32, 48) and ext.parent == "gripper_root"
        R = ext.matrix[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert ext.matrix[0, 3] > world.config.gripper.width_max / 2  # behind the right pad
        assert ext.matrix[0, 2] < 0  # looking through the gel toward the object
        info = cam.info()
        assert (info.kind, info.extra["role"], info.serial) == ("camera", "tactile", "sim-tactile")
        await cam.open()
        try:
            f0 = await cam.read(1.0)
            assert f0.color.shape == (48, 32, 3) and f0.depth.shape == (48, 32)
            with pytest.raises(HalTimeoutError, match="no new frame is due"):
                await cam.read(1.0)
            clock.advance(1.0 / 50.0)
            f1 = await cam.read(1.0)
            assert f1.seq == f0.seq + 1
            assert f1.t_device - f0.t_device == pytest.approx(0.02, abs=1e-6)
            assert f1.t_host == pytest.approx(clock.t)
            clock.advance(3.0 / 50.0)  # two frames pass unread
            await cam.read(1.0)
            assert cam.dropped_frames == 2
            world.inject("camera_stop")
            clock.advance(1.0 / 50.0)
            with pytest.raises(HalTimeoutError, match="stopped"):
                await cam.read(1.0)
        finally:
            await cam.close()

    run(main())


def test_the_tactile_camera_sets_up_every_attribute_of_a_sim_camera() -> None:
    """It reuses SimCamera's frame timing without its constructor: any state that SimCamera
    gains must be initialised here too."""
    hal, _, _, _ = _tactile_hal()
    sim_cam, tactile = hal.cameras["global"], hal.cameras["tactile"]
    assert isinstance(sim_cam, SimCamera) and isinstance(tactile, TactileCamera)
    assert set(vars(sim_cam)) <= set(vars(tactile))


class _Monotonic:
    def now(self) -> float:
        return time.monotonic()


def test_realtime_frames_arrive_on_schedule() -> None:
    cfg = hal_config(cameras={"tactile": {"backend": "sim", "fps": 40.0}})
    ctx = BuildContext(config=cfg, clock=_Monotonic(), lockstep=False, seed=0)
    hal = build_hal(ctx)
    world = world_from_context(ctx)

    async def main() -> None:
        cam = hal.cameras["tactile"]
        await cam.open()
        try:
            frames = [await cam.read(1.0) for _ in range(5)]
        finally:
            await cam.close()
        seqs = [f.seq for f in frames]
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
        gaps = np.diff([f.t_device for f in frames])
        assert np.all(gaps > 0.5 / 40.0)
        assert all(f.color.shape == (64, 64, 3) for f in frames)

    run(main())
    assert world.closed


# ----------------------------------------------------------------------------- config


def test_config_turns_the_pad_on_and_checks_it() -> None:
    from vista_rt.configio import ConfigError, load_config

    assert HalConfig().cameras.tactile is None and "cameras.tactile" not in HalConfig().backends()
    cfg = load_config(None, ["hal.cameras.tactile.backend=sim"])
    t = cfg.hal.cameras.tactile
    assert isinstance(t, SimTactileConfig)
    assert (t.width, t.height, t.fps, t.fingers) == (64, 64, 20.0, "both")
    assert cfg.hal.backends()["cameras.tactile"] == "sim" and cfg.hal.is_sim
    assert "tactile" in cfg.recorder.cameras
    with pytest.raises(ConfigError, match="width must be even"):
        load_config(None, ["hal.cameras.tactile.width=33"])
    with pytest.raises(ConfigError, match="cannot be mixed"):
        load_config(None, ["hal.cameras.tactile.backend=sim", "hal.arm.backend=ur3", "hal.arm.host=10.0.0.2"])
    with pytest.raises(HalConfigError, match="pad_start"):
        build(hal_config(cameras={"tactile": {"pad_start": 0.09}}))
    with pytest.raises(HalConfigError, match="past the fingertip"):
        build(hal_config(cameras={"tactile": {"pad_start": 0.05, "pad_length": 0.04}}))
    hal, _, _ = build(hal_config(cameras={"tactile": {"pad_start": 0.04}}))
    lay = hal.cameras["tactile"].layout
    assert (lay.s0, lay.s1) == (0.04, 0.08)
