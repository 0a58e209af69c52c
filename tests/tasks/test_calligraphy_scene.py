"""Calligraphy scene: variants, options, the compliant brush felt by the fingers, ink on the
paper texture, the platform shift, and the HSR / WSR / SQI detectors on crafted episodes.

The brush is moved here by commanding the simulated arm and gripper controllers directly
with ground-truth positions (a test rig, not a policy): the expert is tested elsewhere.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from hw.config import HalConfig
from hw.interfaces import ServoCommand
from hw.sim.world import SimWorld
from hw.types import GripperCommand, Waypoint
from vista_rt.configio import ConfigError
from vista_rt.perception.vdf import fill_missing, sample_vdf
from vista_rt.policy.calligraphy_expert import writing_orientation, z_deformation
from vista_rt.runtime.service import EpisodeOutcome
from vista_rt.tasks.base import TASKS, get_task, resolve_variants
from vista_rt.tasks.calligraphy import (
    HANDLE_LEN,
    PAPER_HALF,
    CalligraphyEvaluator,
    CalligraphyOptions,
    CalligraphyScene,
    CalligraphyTask,
    parse_options,
    parse_variant,
)


class _Clock:
    def __init__(self) -> None:
        self.world: SimWorld | None = None

    def now(self) -> float:
        return self.world.time if self.world is not None else 0.0


def _world(variants: list[str], seed: int = 0, **opts: object) -> tuple[SimWorld, CalligraphyScene]:
    scene = CalligraphyScene(variants, CalligraphyOptions.model_validate(opts))
    clock = _Clock()
    world = SimWorld(HalConfig(), clock, True, seed, [scene.element()])
    clock.world = world
    return world, scene


# ---------------------------------------------------------------------- variants and options


def test_task_is_registered_with_seen_and_unseen_sets() -> None:
    assert TASKS["calligraphy"] == "vista_rt.tasks.calligraphy:CalligraphyTask"
    task = get_task("calligraphy")
    assert isinstance(task, CalligraphyTask)
    seen = set(task.seen_variants())
    assert len(seen) == 30 and "brush-10mm-25mm@h2" in seen
    unseen = set(resolve_variants(task, ["unseen"]))
    assert "brush-10mm-25mm@h-2" in unseen and "brush-6mm-20mm@h0" in unseen
    assert not seen & unseen
    assert {parse_variant(n).height_cm for n in seen} == {0, 1, 2, 3, 4}
    assert task.disturbances() == ["platform-shift"]
    with pytest.raises(ValueError, match="brush-<d>mm-<b>mm@h<k>"):
        parse_variant("brush-10mm")


def test_options_are_validated_with_one_line_per_problem() -> None:
    assert parse_options({}).sqi_threshold == 0.8
    with pytest.raises(ConfigError) as err:
        parse_options({"sqi_treshold": 0.7, "shift_m": 0.5})
    lines = str(err.value).splitlines()
    assert len(lines) == 2
    assert any(ln.startswith("task.options.sqi_treshold: unknown key") and "sqi_threshold" in ln for ln in lines)
    assert any(ln.startswith("task.options.shift_m: got 0.5") for ln in lines)


def test_reset_builds_the_drawn_brush_and_platform() -> None:
    world, scene = _world(["brush-8mm-15mm@h-2"], platform_base_m=0.03)
    try:
        m, ids = world.model, scene.ids
        assert m.geom_size[ids["handle"], 0] == pytest.approx(0.004)
        assert m.body_pos[ids["tuft"], 2] == pytest.approx(-0.015)
        assert scene.paper_z() == pytest.approx(0.01)
        assert world.data.mocap_pos[ids["mocap"], 2] == pytest.approx(0.01)
        start = scene.brush_position(world)
        world.step(500)  # one second: the brush hangs still in its rack
        end = scene.brush_position(world)
        assert np.linalg.norm(end - start) < 0.001
        axis = world.data.xmat[ids["brush"]].reshape(3, 3)[:, 2]
        assert axis[2] > math.cos(math.radians(1.0))
        assert not scene.tip_contact and scene.compression < 0.0002
        assert end[2] + HANDLE_LEN == pytest.approx(0.145, abs=0.002)
    finally:
        world.close()


# ---------------------------------------------------------------------- ink and texture


def test_ink_is_copied_into_the_paper_texture_and_seen_by_the_global_camera() -> None:
    world, scene = _world(["brush-10mm-25mm@h2"])
    try:
        tex = scene.ids["tex"]
        before = world.texture_versions.get(tex, 0)
        cx, cy = scene.paper.geometry.center_xy
        scene.paper.stamp((cx - 0.04, cy), 0.006, (cx + 0.04, cy), 0.006)
        world.step(60)  # > 0.1 s: the next texture upload
        assert world.texture_versions[tex] > before
        m = world.model
        h, w = int(m.tex_height[tex]), int(m.tex_width[tex])
        texture = m.tex_data[int(m.tex_adr[tex]) : int(m.tex_adr[tex]) + h * w * 3].reshape(h, w, 3)
        u, v = (round(c) for c in scene.paper.geometry.to_pixel(cx, cy))
        assert texture[v, u].max() < 60 and texture[10, 10].min() > 200
        rgb, _ = world.render("global")
        # project the stroke's middle into the global image
        from hw.sim.camera import SimCamera

        cam = SimCamera("global", HalConfig().cameras.global_, world)  # type: ignore[arg-type]
        T = np.linalg.inv(cam.extrinsics.matrix)
        K = cam.intrinsics.matrix()
        p = T[:3, :3] @ np.array([cx, cy, scene.paper_z()]) + T[:3, 3]
        pu, pv = (K[:2, :2] @ (p[:2] / p[2]) + K[:2, 2]).round().astype(int)
        q = T[:3, :3] @ np.array([cx, cy + 0.04, scene.paper_z()]) + T[:3, 3]
        qu, qv = (K[:2, :2] @ (q[:2] / q[2]) + K[:2, 2]).round().astype(int)
        assert rgb[pv, pu].mean() < 80  # ink
        assert rgb[qv, qu].mean() > 180  # blank paper 4 cm away
    finally:
        world.close()


def test_platform_shift_moves_the_paper_smoothly() -> None:
    world, scene = _world(["brush-10mm-25mm@h1"])
    try:
        z0 = scene.paper_z()
        scene.schedule_shift(world.time, 0.01, 0.5)
        zs = []
        for _ in range(12):
            world.step(25)  # 50 ms
            zs.append(scene.paper_z())
        assert np.all(np.diff(zs) >= -1e-12)
        assert max(np.diff([z0, *zs])) < 0.0016  # no jump: at most ~3 cm/s
        assert zs[4] - z0 == pytest.approx(0.005, abs=0.0005)  # half way at 0.25 s
        assert zs[-1] - z0 == pytest.approx(0.01)
        assert world.data.mocap_pos[scene.ids["mocap"], 2] == pytest.approx(z0 + 0.01)
        with pytest.raises(ValueError, match="duration"):
            scene.schedule_shift(world.time, 0.01, 0.0)
    finally:
        world.close()


# ---------------------------------------------------------------------- a scripted rig


@dataclass
class RigRecord:
    press: list[tuple[float, float, float]] = field(default_factory=list)  # (depth, compression, dz)
    outcome: EpisodeOutcome | None = None
    dropped_brush_z: float = 0.0


class Rig:
    """Drives the simulated arm and gripper controllers directly (ground-truth targets)."""

    def __init__(self, world: SimWorld, evaluator: CalligraphyEvaluator) -> None:
        self.world = world
        self.ev = evaluator
        self._next_tick = world.time

    def run(self, seconds: float) -> None:
        end = self.world.time + seconds
        while self.world.time < end - 1e-9:
            self.world.step(5)
            if self.world.time >= self._next_tick:
                self.ev.tick(self.world.time)
                self._next_tick += 0.05

    def move(self, pos: np.ndarray, rotvec: np.ndarray, speed: float = 0.1) -> None:
        w = self.world
        p0 = w.arm_ctl.measured_tcp_pose()
        r0, r1 = Rotation.from_rotvec(p0[3:]), Rotation.from_rotvec(rotvec)
        dist = float(np.linalg.norm(pos - p0[:3]))
        duration = max(dist / speed, (r1 * r0.inv()).magnitude() / 0.8, 0.2)
        n = math.ceil(duration / 0.05)
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))
        t0 = w.time
        wps = []
        for i in range(1, n + 1):
            a = i / n
            s = a * a * (3 - 2 * a)
            wps.append(Waypoint(t0 + 0.05 * i, np.concatenate([p0[:3] + s * (pos - p0[:3]), slerp(s).as_rotvec()])))
        w.arm_ctl.servo(ServoCommand(tuple(wps)))
        self.run(duration + 0.3)

    def grip(self, width: float) -> None:
        self.world.gripper_ctl.move(GripperCommand(width=width, speed=0.05, force=20.0))


def _dz(world: SimWorld) -> float:
    gt = world.edge_ground_truth()
    return z_deformation(fill_missing(sample_vdf(gt.left, gt.right, gt.left_rest, gt.right_rest, 16)))


@pytest.fixture(scope="module")
def rig_record() -> Iterator[RigRecord]:
    """Pick the brush, press it on the paper step by step, then open the fingers mid-air."""
    world, scene = _world(["brush-10mm-25mm@h2"], seed=3)
    ev = CalligraphyEvaluator(world, scene, scene.options, None)
    ev.start()
    rig = Rig(world, ev)
    rec = RigRecord()
    try:
        rot = writing_orientation()
        b = scene.brush_position(world)
        grip_z = b[2] + HANDLE_LEN - 0.016
        rig.grip(0.02)
        rig.move(np.array([b[0] - 0.01, b[1], grip_z]), rot, speed=0.15)
        rig.move(np.array([b[0] + 0.03, b[1], grip_z]), rot)
        rig.grip(0.0)
        rig.run(0.8)
        tcp = world.arm_ctl.measured_tcp_pose()
        rig.move(tcp[:3] + np.array([0.0, 0.0, 0.012]), rot)
        rig.move(tcp[:3] + np.array([-0.035, 0.0, 0.06]), rot)
        tip_offset = world.arm_ctl.measured_tcp_pose()[2] - world.data.site_xpos[scene.ids["tip_site"], 2]
        cx, cy = scene.paper.geometry.center_xy
        touch_z = scene.paper_z() + tip_offset
        rig.move(np.array([cx + 0.03, cy, touch_z + 0.01]), rot)
        rig.run(0.3)
        for depth in (-0.004, 0.0, 0.002, 0.004, 0.006, 0.008):
            rig.move(np.array([cx + 0.03, cy, touch_z - depth]), rot, speed=0.02)
            rig.run(0.3)
            rec.press.append((depth, scene.compression, _dz(world)))
        rig.move(np.array([cx + 0.03, cy, touch_z + 0.05]), rot)
        rig.grip(0.06)  # let go mid-air: the brush falls
        rig.run(1.0)
        rec.dropped_brush_z = float(scene.brush_position(world)[2])
        rec.outcome = ev.finish(True, "")
        yield rec
    finally:
        world.close()


def test_pressing_the_tip_compresses_the_tuft_and_bends_the_fingers_out_of_plane(rig_record: RigRecord) -> None:
    depth, comp, dz = (np.array(c) for c in zip(*rig_record.press, strict=True))
    air = dz[0]  # 4 mm above the paper: the fingers carry only the brush's weight
    assert comp[0] < 0.0002
    pressed = depth > 0
    assert np.all(np.diff(comp[pressed]) > 0)  # pressing deeper compresses the tuft more ...
    assert np.all(np.diff(dz[pressed]) > 0)  # ... and the fingers feel it as z-deformation
    assert dz[-1] - air > 0.0008
    assert comp[-1] > 0.003


def test_a_brush_let_go_in_the_air_is_a_drop(rig_record: RigRecord) -> None:
    out = rig_record.outcome
    assert out is not None
    assert out.metrics["hsr"] == 0.0
    assert not out.success
    assert out.reason.startswith("brush dropped at")
    assert rig_record.dropped_brush_z < 0.09  # it really fell


# ---------------------------------------------------------------------- crafted detector cases


@pytest.fixture(scope="module")
def cell() -> Iterator[tuple[SimWorld, CalligraphyScene]]:
    world, scene = _world(["brush-10mm-25mm@h2"])
    yield world, scene
    world.close()


def _crafted(cell: tuple[SimWorld, CalligraphyScene], held: bool = True) -> CalligraphyEvaluator:
    """An evaluator in the state of an episode whose brush was picked (and still held)."""
    world, scene = cell
    world.reset(0)
    ev = CalligraphyEvaluator(world, scene, scene.options, None)
    ev.start()
    ev.picked = held
    ev.held_now = held
    return ev


def test_a_dot_is_not_a_written_stroke_even_with_a_high_sqi(cell: tuple[SimWorld, CalligraphyScene]) -> None:
    ev = _crafted(cell)
    cx, cy = cell[1].paper.geometry.center_xy
    cell[1].paper.stamp((cx, cy), 0.006)
    out = ev.finish(True, "")
    assert out.metrics["sqi"] > 0.9 and out.metrics["hsr"] == 1.0
    assert out.metrics["wsr"] == 0.0 and not out.success
    assert out.reason.startswith("dot-like stroke")


def test_a_long_clean_stroke_with_the_brush_held_is_a_success(cell: tuple[SimWorld, CalligraphyScene]) -> None:
    ev = _crafted(cell)
    cx, cy = cell[1].paper.geometry.center_xy
    cell[1].paper.stamp((cx + 0.045, cy), 0.004, (cx - 0.045, cy), 0.004)
    out = ev.finish(True, "")
    assert out.success, out.reason
    assert out.metrics["stroke_length_mm"] == pytest.approx(93.0, abs=2.0)  # 9 cm + the round ends
    assert out.metrics["stroke_width_mm"] == pytest.approx(4.0, abs=0.3)
    assert out.info["variant"] == "brush-10mm-25mm@h2"


def test_a_broken_stroke_fails_on_its_quality(cell: tuple[SimWorld, CalligraphyScene]) -> None:
    ev = _crafted(cell)
    cx, cy = cell[1].paper.geometry.center_xy
    for k in range(5):  # five dabs along 9 cm
        x = cx + 0.045 - 0.0225 * k
        cell[1].paper.stamp((x, cy), 0.004, (x - 0.008, cy), 0.004)
    out = ev.finish(True, "")
    assert out.metrics["wsr"] == 1.0  # long enough ...
    assert out.metrics["lcr"] < 0.3 and out.metrics["sqi"] < 0.8  # ... but broken
    assert not out.success and out.reason.startswith("poor stroke")


def test_a_stroke_without_ever_holding_the_brush_is_no_success(cell: tuple[SimWorld, CalligraphyScene]) -> None:
    ev = _crafted(cell, held=False)
    cx, cy = cell[1].paper.geometry.center_xy
    cell[1].paper.stamp((cx + 0.045, cy), 0.004, (cx - 0.045, cy), 0.004)
    out = ev.finish(False, "time limit 12.0 s reached")
    assert out.metrics["hsr"] == 0.0 and not out.success
    assert out.reason.startswith("brush never picked")
    assert PAPER_HALF[0] > 0.045  # the crafted strokes are on the sheet
