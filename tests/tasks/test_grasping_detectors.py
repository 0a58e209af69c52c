"""Cross-Scale Object Grasping: every success/failure detector on crafted episodes.

The episodes are driven directly on the simulated world (the arm and gripper controllers that
run inside the physics step, no cameras, no service), with the task's own scene and evaluator,
so each one takes a fraction of a second.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from hw.config import SimArmConfig
from hw.interfaces import ServoCommand
from hw.sim.world import SimWorld
from hw.types import GripperCommand, Waypoint
from vista_rt.config import Config
from vista_rt.configio import ConfigError
from vista_rt.runtime.service import EpisodeOutcome
from vista_rt.tasks import objects as ob
from vista_rt.tasks.base import resolve_variants
from vista_rt.tasks.grasping import GraspEvaluator, GraspingTask, parse_options

TICK = 0.05
QUIET = {"position_noise": 0.0, "yaw_noise_deg": 0.0, "mass_jitter": 0.0, "friction_jitter": 0.0}


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


class Rig:
    """One world with the grasping scene, its evaluator, and scripted arm/gripper motions."""

    def __init__(self, variant: str | None, disturbance: str | None = None, **options: Any) -> None:
        task_cfg: dict[str, Any] = {"options": {**QUIET, **options}, "disturbance": disturbance}
        if variant is not None:
            task_cfg["variants"] = [variant]
        self.cfg = Config.model_validate({"task": task_cfg})
        self.task = GraspingTask()
        elements = self.task.scene_elements(self.cfg)
        self.clock = _Clock()
        self.world = SimWorld(self.cfg.hal, self.clock, True, 0, elements)
        ev = self.task.evaluator(self.cfg, self.world)
        assert isinstance(ev, GraspEvaluator)
        self.ev = ev
        self.ev.start()
        self.scene = ev.scene
        self.p = ev.p
        arm = self.cfg.hal.arm
        assert isinstance(arm, SimArmConfig)
        self.tcp = np.array(arm.home_pose, dtype=np.float64)

    def close(self) -> None:
        self.world.close()

    # ------------------------------------------------------------------ time
    def run(self, seconds: float) -> None:
        for _ in range(max(1, round(seconds / TICK))):
            self.clock.t += TICK
            self.world.step_until(self.clock.t)
            self.ev.tick(self.clock.t)

    def move(self, xyz: tuple[float, float, float] | np.ndarray, seconds: float) -> None:
        start = self.tcp.copy()
        goal = start.copy()
        goal[:3] = xyz
        n = max(1, round(seconds / TICK))
        for i in range(n):
            pose = start + (goal - start) * (i + 1) / n
            self.world.arm_ctl.servo(ServoCommand((Waypoint(self.clock.t + TICK, pose),)))
            self.run(TICK)
        self.tcp = goal
        self.run(0.2)

    def width(self, w: float, force: float = 40.0) -> None:
        self.world.gripper_ctl.move(GripperCommand(width=max(0.0, w), speed=0.1, force=force))

    # ------------------------------------------------------------------ motions
    @property
    def object_pos(self) -> np.ndarray:
        return np.array(self.world.data.xpos[self.p.body])

    def grasp_height(self) -> float:
        return max(self.p.spec.height - 0.025, 0.006) + self.cfg.hal.sim.table_height

    def grasp(self, squeeze: float, at: np.ndarray | None = None) -> float:
        """Down to the object (or ``at``), close until a finger touches it, then set the goal
        ``squeeze`` metres below that opening. Returns the opening at first touch."""
        xy = self.p.start[:2] if at is None else at
        z = self.grasp_height()
        self.move((xy[0], xy[1], z + 0.05), 1.0)
        self.move((xy[0], xy[1], z), 0.6)
        w = self.world.gripper_width()
        while w > 0.0005 and not self.world.edge_ground_truth().in_contact:
            w = max(0.0, w - 0.002)
            self.width(w)
            self.run(TICK)
        touch = self.world.gripper_width()
        self.width(touch - squeeze)
        self.run(0.5)
        return touch

    def lift(self, dz: float, seconds: float = 1.0) -> None:
        x, y, z = self.tcp[:3]
        self.move((x, y, z + dz), seconds)

    def finish(self) -> EpisodeOutcome:
        return self.ev.finish(True, "policy finished (done)")


@pytest.fixture
def rig_factory() -> Iterator[Any]:
    rigs: list[Rig] = []

    def make(variant: str | None, disturbance: str | None = None, **options: Any) -> Rig:
        r = Rig(variant, disturbance, **options)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


# --------------------------------------------------------------------------- success


def test_a_place_at_the_target_counts_as_success(rig_factory: Any) -> None:
    r = rig_factory("box-4cm")
    r.grasp(0.008)
    r.lift(0.08)
    tx, ty = r.p.target
    r.move((tx, ty, r.tcp[2]), 1.2)
    r.move((tx, ty, r.grasp_height() + 0.002), 1.0)
    r.width(0.07)
    r.run(0.5)
    r.lift(0.06, 0.6)
    out = r.finish()
    assert out.success, out.reason
    assert out.reason.startswith("placed ")
    m = out.metrics
    assert m["success"] == 1.0 and m["fall_off"] == 0.0 and m["damage"] == 0.0 and m["regrasps"] == 0.0
    assert m["lift_m"] > 0.07 and m["place_error_m"] < 0.01
    assert out.info == {"variant": "box-4cm", "group": "seen", "disturbance": "none"}


def test_an_object_placed_off_target_or_still_held_is_not_a_success(rig_factory: Any) -> None:
    r = rig_factory("cylinder-3cm")
    r.grasp(0.008)
    r.lift(0.08)
    tx, ty = r.p.target
    r.move((tx - 0.05, ty, r.tcp[2]), 1.0)  # 5 cm short of the target
    r.move((tx - 0.05, ty, r.grasp_height() + 0.002), 1.0)
    out = r.finish()
    assert not out.success and out.reason == "not released: the object is still in the fingers"
    r.width(0.07)
    r.run(0.5)
    r.lift(0.05, 0.5)
    out = r.finish()
    assert not out.success
    assert out.reason.startswith("placed 5.") and "(tolerance 2.5 cm)" in out.reason
    assert out.metrics["fall_off"] == 0.0  # set down, not dropped


# --------------------------------------------------------------------------- fall-off


def test_a_drop_after_lift_counts_as_fall_off(rig_factory: Any) -> None:
    r = rig_factory("box-4cm")
    r.grasp(0.008)
    r.lift(0.05)
    r.width(0.07)  # let go in the air
    r.run(0.6)
    out = r.finish()
    assert not out.success
    assert out.metrics["fall_off"] == 1.0
    assert out.reason == "dropped during lift"
    assert r.object_pos[2] == pytest.approx(r.p.start[2], abs=0.005)  # back on the table


def test_a_drop_on_the_way_is_a_drop_during_transport(rig_factory: Any) -> None:
    r = rig_factory("cylinder-2cm")
    r.grasp(0.008)
    r.lift(0.08)
    x, y, z = r.tcp[:3]
    r.move((x + 0.06, y, z), 0.8)
    r.width(0.07)
    r.run(0.6)
    out = r.finish()
    assert out.metrics["fall_off"] == 1.0 and out.reason == "dropped during transport"


def test_closing_beside_the_object_is_lifted_empty(rig_factory: Any) -> None:
    r = rig_factory("box-2cm")
    r.grasp(0.004, at=r.p.start[:2] + np.array([0.0, 0.07]))  # 7 cm beside it: closes on nothing
    r.lift(0.08)
    out = r.finish()
    assert not out.success and out.metrics["fall_off"] == 0.0 and out.metrics["lift_m"] < 0.005
    assert out.reason.startswith("closed to ") and out.reason.endswith(" cm and lifted empty")


def test_a_slipping_grip_is_not_a_lift(rig_factory: Any) -> None:
    # the heavy, slippery box with a feather grip: the fingers slide up, the box stays
    r = rig_factory("box-6cm")
    r.grasp(0.002)
    r.lift(0.08)
    out = r.finish()
    assert not out.success and out.metrics["fall_off"] == 0.0
    assert out.metrics["lift_m"] < 0.01


# --------------------------------------------------------------------------- damage


def test_a_crushed_tofu_counts_as_damage(rig_factory: Any) -> None:
    r = rig_factory("tofu")
    touch = r.grasp(0.0)
    r.width(touch - 0.04)  # squeeze hard: far beyond the break force
    r.run(0.5)
    out = r.finish()
    assert out.metrics["damage"] == 1.0 and not out.success
    assert out.reason.startswith("tofu crushed (grip force ") and out.reason.endswith(" N > 6 N)")
    fr = r.p.fragile
    assert isinstance(fr, ob.TofuModel) and fr.damage_value > 6.0
    assert out.metrics["fragile_peak"] > 6.0


def test_a_gentle_grip_lifts_the_tofu_undamaged(rig_factory: Any) -> None:
    r = rig_factory("tofu")
    r.grasp(0.008)
    r.lift(0.05)
    out = r.finish()
    assert out.metrics["damage"] == 0.0
    assert r.object_pos[2] - r.p.start[2] > 0.04  # held
    assert 1.0 < out.metrics["fragile_peak"] < 6.0


def test_a_creased_card_counts_as_damage(rig_factory: Any) -> None:
    r = rig_factory("card")
    touch = r.grasp(0.0)
    r.width(touch - 0.03)
    r.run(0.5)
    out = r.finish()
    assert out.metrics["damage"] == 1.0 and not out.success
    assert out.reason.startswith("card creased (bent ") and out.reason.endswith(" deg > 4.5 deg)")
    fr = r.p.fragile
    assert isinstance(fr, ob.CardModel) and fr.damaged
    # the crease stays when the squeeze ends
    r.width(0.08)
    r.run(0.5)
    q = r.world.data.qpos[fr.qadr]
    assert float(np.max(np.abs(q - fr.rest_qpos()))) > math.radians(3.0)


def test_a_gentle_pinch_lifts_the_card_uncreased(rig_factory: Any) -> None:
    r = rig_factory("card")
    r.grasp(0.008)
    r.lift(0.05)
    out = r.finish()
    assert out.metrics["damage"] == 0.0
    assert r.object_pos[2] - r.p.start[2] > 0.04
    assert out.metrics["fragile_peak"] < 4.5  # degrees of bend beyond the rest shape


# --------------------------------------------------------------------------- knock


def test_the_knock_pushes_a_lifted_object_back_onto_the_table(rig_factory: Any) -> None:
    r = rig_factory("box-3cm", disturbance="knock")
    r.grasp(0.008)
    r.lift(0.08, 1.5)
    r.run(0.5)
    out = r.finish()
    assert out.metrics["knocks"] == 1.0
    assert out.metrics["fall_off"] == 0.0  # the knock's doing, not a drop
    assert out.info["disturbance"] == "knock"
    pos = r.object_pos
    assert pos[2] == pytest.approx(r.p.start[2], abs=0.005)  # standing on the table again
    assert float(np.hypot(*(pos[:2] - r.p.start[:2]))) < 0.05
    assert not r.world.edge_ground_truth().in_contact
    # contacts with the fingers are back: a second grasp lifts it
    r.width(0.08)
    r.run(0.3)
    r.p.start[:2] = pos[:2]
    r.grasp(0.008)
    r.lift(0.05)
    out = r.finish()
    assert out.metrics["regrasps"] == 1.0 and out.metrics["knocks"] == 1.0
    assert r.object_pos[2] - r.p.start[2] > 0.04


def test_no_knock_without_the_disturbance(rig_factory: Any) -> None:
    r = rig_factory("box-3cm")
    r.grasp(0.008)
    r.lift(0.08)
    out = r.finish()
    assert out.metrics["knocks"] == 0.0 and r.object_pos[2] - r.p.start[2] > 0.07


# --------------------------------------------------------------------------- catalogue and options


def test_variants_seen_and_unseen() -> None:
    task = GraspingTask()
    names = task.variant_names()
    assert {"box-1cm", "cylinder-1.5cm", "box-6cm", "tofu", "card"} <= set(names) and len(names) == 16
    seen = resolve_variants(task, ["seen"])
    assert sorted(seen) == sorted(f"{s}-{w}cm" for s in ("box", "cylinder") for w in ("1.5", "2", "3", "4", "6"))
    unseen = resolve_variants(task, ["unseen"])
    assert set(unseen) == {"box-1cm", "cylinder-1cm", "box-5cm", "cylinder-5cm", "tofu", "card"}
    assert ob.CATALOGUE["cylinder-1.5cm"].width == pytest.approx(0.015)
    assert task.disturbances() == ["knock"]


def test_no_variant_selected_is_the_configured_tabletop_object(rig_factory: Any) -> None:
    r = rig_factory(None)
    assert r.p.spec.name == "default" and r.p.spec.kind == "box" and r.p.spec.width == pytest.approx(0.04)
    assert "object" in r.world.object_bodies
    # a configured cylinder: hal.sim.object is honoured
    cfg = Config.model_validate({"hal": {"sim": {"object": {"shape": "cylinder", "width": 0.03}}}})
    task = GraspingTask()
    world = SimWorld(cfg.hal, _Clock(), True, 0, task.scene_elements(cfg))
    try:
        ev = task.evaluator(cfg, world)
        assert isinstance(ev, GraspEvaluator) and ev.p.spec.kind == "cylinder" and ev.p.spec.width == 0.03
    finally:
        world.close()


def test_bad_options_are_refused_with_one_line_each() -> None:
    with pytest.raises(ConfigError) as exc:
        parse_options({"tofu_break_force": -1, "colour": "red"})
    lines = str(exc.value).splitlines()
    assert any(ln.startswith("task.options.tofu_break_force: got -1") for ln in lines), lines
    assert any(ln.startswith("task.options.colour: unknown key (expected one of: place_offset") for ln in lines)
    with pytest.raises(ConfigError, match=r"task.options.place_offset: got \[0.5, 0.0\]"):
        parse_options({"place_offset": [0.5, 0.0]})
    assert parse_options({}).place_offset == (0.12, 0.0)
