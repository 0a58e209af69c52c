"""Cap Unscrewing scene: thread mechanics, SR/DR detectors on crafted states, options, variants."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from hw.config import HalConfig
from hw.registry import BuildContext, build_hal
from hw.sim.world import SimWorld
from vista_rt.config import Config
from vista_rt.configio import ConfigError
from vista_rt.tasks.base import get_task, resolve_variants
from vista_rt.tasks.cap import (
    BREAKAWAY_ANGLE,
    HIDDEN_GROUP,
    CapEvaluator,
    CapOptions,
    CapScene,
    CapUnscrewingTask,
    parse_options,
)


class _Clock:
    def now(self) -> float:
        return 0.0


def _world(variants: list[str], **opts: float) -> tuple[SimWorld, CapScene]:
    scene = CapScene(variants, CapOptions.model_validate(opts), table_z=0.0)
    ctx = BuildContext(config=HalConfig(), clock=_Clock(), lockstep=True, seed=0)
    ctx.shared["sim_elements"] = [scene.element()]
    build_hal(ctx)
    world = ctx.shared["sim_world"]
    assert isinstance(world, SimWorld)
    return world, scene


@pytest.fixture(scope="module")
def cell() -> Iterator[tuple[SimWorld, CapScene]]:
    world, scene = _world(["cap-3cm", "cap-6cm"])
    yield world, scene
    world.close()


def _place(world: SimWorld, scene: CapScene, variant: str = "cap-3cm") -> None:
    world.data.xfrc_applied[:] = 0.0
    scene.place(world, variant, (0.0, -0.30))
    world.step(50)  # settle on the feet


def _twist(world: SimWorld, scene: CapScene, torque: float, steps: int) -> None:
    b = scene.require_active()
    world.data.xfrc_applied[b.cap_body, 5] = torque
    world.step(steps)
    world.data.xfrc_applied[b.cap_body, 5] = 0.0


# ---------------------------------------------------------------------- thread mechanics


def test_bottle_stands_still_on_its_feet(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    for variant in ("cap-3cm", "cap-6cm"):
        _place(world, scene, variant)
        pos0, _ = scene.bottle_pose(world)
        world.step(250)
        pos1, R = scene.bottle_pose(world)
        assert np.linalg.norm(pos1 - pos0) < 1e-4
        assert R[2, 2] > math.cos(math.radians(0.5))
        assert abs(scene.thread_angle(world)) < 1e-3


def test_torque_below_breakaway_does_not_loosen_the_cap(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    _place(world, scene)
    spec = scene.require_active().spec
    _twist(world, scene, 0.7 * spec.breakaway_torque, 500)  # 1 s
    assert scene.thread_angle(world) < BREAKAWAY_ANGLE
    assert not scene.state.broken_loose


def test_torque_above_breakaway_turns_the_cap_and_it_rises_by_the_pitch(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    _place(world, scene)
    b = scene.require_active()
    spec = b.spec
    cap_z0 = float(scene.cap_position(world)[2])
    _twist(world, scene, 1.1 * spec.breakaway_torque, 100)
    assert scene.state.broken_loose
    # once loose, the running torque (smaller than the breakaway torque) keeps it turning
    assert spec.running_torque < spec.breakaway_torque
    for _ in range(200):
        if scene.thread_angle(world) > 1.5:
            break
        _twist(world, scene, 1.5 * spec.running_torque, 10)
    angle = scene.thread_angle(world)
    assert angle > 1.0
    world.step(20)
    rise = float(scene.cap_position(world)[2]) - cap_z0
    assert rise == pytest.approx(spec.pitch / (2 * math.pi) * scene.thread_angle(world), rel=0.05)
    assert not scene.state.detached


def test_the_cap_comes_off_after_the_required_rotation(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    _place(world, scene)
    b = scene.require_active()
    spec = b.spec
    _twist(world, scene, 1.2 * spec.breakaway_torque, 60)
    for _ in range(2000):
        if scene.state.detached:
            break
        _twist(world, scene, 2.0 * spec.running_torque, 5)
    assert scene.state.detached
    assert scene.thread_angle(world) >= spec.required_rotation
    world.data.qvel[b.cap_dof : b.cap_dof + 6] = 0.0
    # free: a small upward pull lifts the cap off; the bottle stays on the table
    bottle0, _ = scene.bottle_pose(world)
    world.data.xfrc_applied[b.cap_body, 2] = 2.0 * spec.cap_mass * 9.81
    world.step(100)
    world.data.xfrc_applied[b.cap_body, 2] = 0.0
    bottle1, _ = scene.bottle_pose(world)
    assert float(scene.cap_position(world)[2]) - (float(bottle1[2]) + spec.seat_z) > 0.01
    assert np.linalg.norm(bottle1 - bottle0) < 1e-3


def test_a_lateral_push_slides_the_free_standing_bottle(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    _place(world, scene)
    b = scene.require_active()
    weight = (b.spec.bottle_mass + b.spec.cap_mass) * 9.81
    world.data.xfrc_applied[b.bottle_body, 0] = 0.5 * b.spec.bottle_friction * weight
    world.step(250)
    assert abs(float(scene.bottle_pose(world)[0][0])) < 1e-3  # static friction holds
    world.data.xfrc_applied[b.bottle_body, 0] = 1.5 * b.spec.bottle_friction * weight
    world.step(250)
    world.data.xfrc_applied[b.bottle_body, 0] = 0.0
    assert float(scene.bottle_pose(world)[0][0]) > 0.01


def test_only_the_drawn_bottle_is_on_the_table_and_visible(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    _place(world, scene, "cap-6cm")
    m = world.model
    on, off = scene.bottles["cap-6cm"], scene.bottles["cap-3cm"]
    assert set(m.geom_group[on.geoms]) == {0}
    assert set(m.geom_group[off.geoms]) == {HIDDEN_GROUP}
    assert m.body_gravcomp[off.bottle_body] == 1.0 and m.body_gravcomp[on.bottle_body] == 0.0
    world.step(100)
    assert float(world.data.xpos[off.bottle_body][2]) == pytest.approx(off.park[2], abs=1e-6)


# ---------------------------------------------------------------------- detectors


def _evaluator(world: SimWorld, scene: CapScene, variant: str = "cap-3cm") -> CapEvaluator:
    _place(world, scene, variant)
    ev = CapEvaluator(scene, world, scene.opts)
    ev.start()
    return ev


def _set_bottle(
    world: SimWorld, scene: CapScene, dxyz: tuple[float, float, float], tilt_deg: float = 0.0, yaw_deg: float = 0.0
) -> None:
    """Move the bottle (and the cap with it) rigidly: shift the base, turn it about the vertical
    by ``yaw_deg`` (from its placed yaw), then tilt it about its own x axis."""
    import mujoco

    b = scene.require_active()
    d = world.data
    a = math.radians(tilt_deg)
    yaw = scene.state.start_yaw + math.radians(yaw_deg)
    q_yaw = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    q_tilt = np.array([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, q_yaw, q_tilt)
    base = d.qpos[b.bottle_qpos : b.bottle_qpos + 3].copy() + np.asarray(dxyz)
    d.qpos[b.bottle_qpos : b.bottle_qpos + 3] = base
    d.qpos[b.bottle_qpos + 3 : b.bottle_qpos + 7] = q
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    d.qpos[b.cap_qpos : b.cap_qpos + 3] = base + R.reshape(3, 3) @ np.array([0.0, 0.0, b.spec.seat_z])
    d.qpos[b.cap_qpos + 3 : b.cap_qpos + 7] = q
    mujoco.mj_forward(world.model, d)


def _turn_thread(world: SimWorld, scene: CapScene, angle: float) -> None:
    """Put the thread at ``angle`` (the scene's step hook then does breakaway/detach)."""
    import mujoco

    b = scene.require_active()
    world.data.qpos[b.turn_qpos] = angle
    mujoco.mj_forward(world.model, world.data)
    scene.on_step(world)


def test_tipped_bottle_counts_as_dislocated(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _set_bottle(world, scene, (0.0, 0.0, 0.0), tilt_deg=23.0)
    ev.tick(0.05)
    _set_bottle(world, scene, (0.0, 0.0, 0.0), tilt_deg=0.0)  # even if it rocks back later
    out = ev.finish(True, "policy finished (hold)")
    assert not out.success
    assert out.metrics["dislocated"] == 1.0
    assert out.reason == "bottle tipped 23 deg"
    assert out.metrics["tilt_deg"] == pytest.approx(23.0, abs=0.5)


def test_small_tilt_is_not_a_dislocation(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _set_bottle(world, scene, (0.0, 0.0, 0.0), tilt_deg=5.0)
    ev.tick(0.05)
    out = ev.finish(True, "policy finished (hold)")
    assert out.metrics["dislocated"] == 0.0


def test_moved_bottle_counts_as_dislocated(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _set_bottle(world, scene, (0.012, 0.012, 0.0))
    ev.tick(0.05)
    out = ev.finish(True, "policy finished (hold)")
    assert out.metrics["dislocated"] == 1.0
    assert out.reason == "bottle moved 1.7 cm"


def test_lifted_bottle_counts_as_dislocated(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _set_bottle(world, scene, (0.0, 0.0, 0.02))
    ev.tick(0.05)
    out = ev.finish(True, "policy finished (hold)")
    assert out.metrics["dislocated"] == 1.0
    assert out.reason.startswith("bottle lifted 2.0 cm")


def test_cap_rotated_enough_is_a_success(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    spec = scene.require_active().spec
    _turn_thread(world, scene, spec.required_rotation + 0.01)
    assert scene.state.detached and world.data.eq_active[scene.require_active().weld] == 0
    ev.tick(0.05)
    out = ev.finish(True, "policy finished (hold)")
    assert out.success
    assert out.metrics["success"] == 1.0 and out.metrics["unscrewed"] == 1.0
    assert out.metrics["rotation_deg"] == pytest.approx(math.degrees(spec.required_rotation + 0.01))
    assert out.info == {"variant": "cap-3cm", "diameter_cm": "3"}


def test_cap_not_rotated_enough_fails_as_slipped(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _turn_thread(world, scene, math.radians(40.0))
    assert scene.state.broken_loose and not scene.state.detached
    out = ev.finish(True, "policy finished (hold)")
    assert not out.success
    assert out.metrics["dislocated"] == 0.0
    assert out.reason == "cap slipped: rotated 40 deg of 360 deg"
    out = ev.finish(False, "time limit 40.0 s reached")
    assert out.reason == "time limit 40.0 s reached: cap rotated 40 deg of 360 deg"


def test_a_bottle_that_turned_with_the_cap_says_so(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _turn_thread(world, scene, math.radians(40.0))
    _set_bottle(world, scene, (0.0, 0.0, 0.0), yaw_deg=35.0)
    ev.tick(0.05)
    out = ev.finish(True, "policy finished (hold)")
    assert not out.success and out.metrics["dislocated"] == 0.0  # turning in place is not a dislocation
    assert out.metrics["bottle_turn_deg"] == pytest.approx(35.0, abs=0.5)
    assert out.reason == "bottle turned 35 deg with the cap: rotated 40 deg of 360 deg"


def test_unscrewed_but_dislocated_is_not_a_success(cell: tuple[SimWorld, CapScene]) -> None:
    world, scene = cell
    ev = _evaluator(world, scene)
    _set_bottle(world, scene, (0.0, 0.0, 0.0), tilt_deg=15.0)
    ev.tick(0.05)
    _set_bottle(world, scene, (0.0, 0.0, 0.0), tilt_deg=0.0)
    _turn_thread(world, scene, scene.require_active().spec.required_rotation + 0.01)
    out = ev.finish(True, "policy finished (hold)")
    assert not out.success
    assert out.metrics["unscrewed"] == 1.0 and out.metrics["dislocated"] == 1.0


# ---------------------------------------------------------------------- task contract


def test_task_is_registered_with_the_paper_sets() -> None:
    task = get_task("cap-unscrewing")
    assert isinstance(task, CapUnscrewingTask)
    assert list(task.variant_names()) == ["cap-2cm", "cap-3cm", "cap-4cm", "cap-5cm", "cap-6cm"]
    assert resolve_variants(task, ["unseen"]) == ["cap-5cm"]
    assert resolve_variants(task, ["seen"]) == ["cap-2cm", "cap-3cm", "cap-4cm", "cap-6cm"]
    groups = CapUnscrewingTask.variant_groups()
    assert groups["min-scale"] == ("cap-2cm",) and groups["max-scale"] == ("cap-6cm",)


def test_scene_holds_only_the_requested_variants() -> None:
    task = CapUnscrewingTask()
    cfg = Config.model_validate({"task": {"name": "cap-unscrewing", "variants": ["cap-2cm", "cap-5cm"]}})
    (element,) = task.scene_elements(cfg)
    assert task.scene is not None and task.scene.variants == ["cap-2cm", "cap-5cm"]
    assert element.worldbody.count("_bottle_free") == 2


def test_options_are_validated_with_one_line_per_problem() -> None:
    assert parse_options({"required_turns": 1.5}).required_turns == 1.5
    with pytest.raises(ConfigError) as err:
        parse_options({"required_turns": -1, "pitch": 0.002})
    assert str(err.value).splitlines() == [
        "task.options.required_turns: got -1 (expected greater than 0.05)",
        "task.options.pitch: unknown key (expected one of: cap_diameter_cm, required_turns, thread_pitch_m, "
        "running_torque_6cm, breakaway_factor, bottle_friction, position_noise_m, tip_limit_deg, move_limit_m, "
        "lift_limit_m)",
    ]
    with pytest.raises(ConfigError) as err:
        parse_options({"cap_diameter_cm": 7})
    assert str(err.value) == "task.options.cap_diameter_cm: got 7 (expected one of 2, 3, 4, 5, 6 cm)"
    with pytest.raises(ConfigError):
        CapUnscrewingTask().scene_elements(
            Config.model_validate({"task": {"name": "cap-unscrewing", "options": {"tip_limit_deg": 0}}})
        )


def test_cap_diameter_option_selects_one_bottle() -> None:
    task = CapUnscrewingTask()

    def cfg(**task_cfg: object) -> Config:
        return Config.model_validate({"task": {"name": "cap-unscrewing", **task_cfg}})

    assert task.episode_variants(cfg(options={"cap_diameter_cm": 5})) == ["cap-5cm"]
    assert task.episode_variants(cfg(options={"cap_diameter_cm": 5}, variants=["unseen"])) == ["cap-5cm"]
    with pytest.raises(ConfigError, match=r"cap-5cm is not in task\.variants"):
        task.episode_variants(cfg(options={"cap_diameter_cm": 5}, variants=["seen"]))
