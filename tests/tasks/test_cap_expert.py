"""Cap-unscrewing expert: its observation channels, cap localisation, and seeded episodes.

The episode tests run the whole service in lockstep. They relax the watchdog's wall-clock
limits (device-call timeout, input staleness): on a shared CI machine a loaded CPU makes those
trip in lockstep although nothing is wrong with the task, and they are not what these tests
check. The wrist camera is left out: the oracle perception and this expert do not use it.
"""

from __future__ import annotations

import asyncio
import math
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from hw.config import HalConfig
from hw.interp import rotvec_to_matrix
from hw.registry import BuildContext, build_hal
from hw.sim.world import SimWorld
from hw.types import ArmState, GripperState, RGBDFrame, RobotMode, SafetyMode
from vista_rt.app import run_episodes
from vista_rt.config import Config
from vista_rt.policy.base import ActionChunk, CameraView, Observation, Policy
from vista_rt.policy.cap_expert import CapExpert, CapExpertParams, Deformation, Phase, yaw_rotvec
from vista_rt.runtime.service import EpisodeResult
from vista_rt.tasks.cap import CapOptions, CapScene, detached_reason

HOME = np.array([0.0, -0.30, 0.25, math.pi, 0.0, 0.0])


# ---------------------------------------------------------------------- channels


def test_deformation_channels_separate_squeeze_imbalance_and_shear() -> None:
    n = 16
    vdf = np.zeros((n, 4), dtype=np.float32)
    vdf[:, 0] = -0.003  # left edge pushed outward
    vdf[:, 2] = 0.002  # right edge pushed outward, less
    vdf[-4:, 1] = 0.004  # fingertips bent sideways in opposite directions (a twist)
    vdf[-4:, 3] = -0.002
    d = Deformation.of(vdf, tip_samples=4)
    assert d.squeeze == pytest.approx(0.0025)
    assert d.imbalance == pytest.approx(0.001)  # the left finger presses harder
    assert d.shear == pytest.approx(0.003)
    assert Deformation.of(np.full((n, 4), np.nan), 4) == Deformation(0.0, 0.0, 0.0)


def test_yaw_turns_the_tool_about_the_vertical() -> None:
    R0 = rotvec_to_matrix(HOME[3:])
    R = rotvec_to_matrix(yaw_rotvec(R0, 0.5))
    assert R[:, 2] == pytest.approx(R0[:, 2], abs=1e-9)  # the tool axis still points down
    x0, x1 = R0[:, 0], R[:, 0]
    assert math.atan2(float(np.cross(x0, x1)[2]), float(x0 @ x1)) == pytest.approx(0.5)  # counter-clockwise


class _Clock:
    def now(self) -> float:
        return 0.0


def _observation(world: SimWorld, hal: Any) -> Observation:
    color, depth = world.render("global")
    cam = hal.cameras["global"]
    view = CameraView(
        frame=RGBDFrame(seq=0, t_host=0.0, t_device=0.0, color=color, depth=depth, serial="sim-global"),
        K=cam.intrinsics.matrix(),
        T_parent_cam=cam.extrinsics.matrix,
        parent="base",
    )
    arm = ArmState(
        t_controller=0.0,
        t_host=0.0,
        tcp_pose=HOME.copy(),
        joints=np.zeros(6),
        tcp_speed=np.zeros(6),
        tcp_force=np.zeros(6),
        safety_mode=SafetyMode.NORMAL,
        robot_mode=RobotMode.RUNNING,
        program_running=True,
        connected=True,
    )
    grip = GripperState(t_host=0.0, t_device=0.0, width=0.08, speed=0.0, force=0.0, moving=False)
    return Observation(
        t=0.0,
        arm=[arm],
        gripper=[grip],
        perception=[],
        vdf_window=np.zeros((1, 16, 4)),
        c_window=np.zeros(1),
        cameras={"global": view},
    )


@pytest.mark.parametrize("variant", ["cap-2cm", "cap-6cm"])
def test_the_cap_is_located_from_the_global_depth(variant: str) -> None:
    scene = CapScene([variant], CapOptions(), table_z=0.0)
    ctx = BuildContext(config=HalConfig(), clock=_Clock(), lockstep=True, seed=0)
    ctx.shared["sim_elements"] = [scene.element()]
    hal = build_hal(ctx)
    world = ctx.shared["sim_world"]
    assert isinstance(world, SimWorld)
    try:
        scene.place(world, variant, (0.012, -0.288))
        expert = CapExpert(CapExpertParams())
        found = expert._locate(_observation(world, hal))
        assert found is not None
        spec = scene.require_active().spec
        assert found[:2] == pytest.approx([0.012, -0.288], abs=0.002)
        assert found[2] == pytest.approx(spec.top_z, abs=0.002)
        assert found[3] == pytest.approx(spec.diameter, abs=0.005)  # seen size, never the truth itself
    finally:
        world.close()


# ---------------------------------------------------------------------- episodes


def _config(variant: str, seed: int) -> Config:
    return Config.model_validate(
        {
            "recorder": {"enabled": False},
            "task": {"name": "cap-unscrewing", "time_limit_s": 45.0, "variants": [variant]},
            "seed": seed,
            "policy": {"name": "expert"},  # these tests are about the expert, whatever checkpoint ships
            "hal": {"cameras": {"wrist": None}},
            "runtime": {
                "watchdog": {"device_timeout_s": 2.0},
                "staleness": {"camera": 60.0, "arm_state": 1.0, "gripper_state": 1.0, "perception": 1.0},
            },
        }
    )


def _run(cfg: Config, wrap: Any = None) -> EpisodeResult:
    import vista_rt.app as app

    original = app.make_policy
    if wrap is not None:
        app.make_policy = lambda c, h, t: wrap(original(c, h, t))  # type: ignore[assignment]
    try:
        summary = asyncio.run(run_episodes(cfg))
    finally:
        app.make_policy = original  # type: ignore[assignment]
    (result,) = summary.results
    return result


@pytest.mark.slow
@pytest.mark.parametrize(("variant", "seed"), [("cap-2cm", 11), ("cap-5cm", 12), ("cap-6cm", 13)])
def test_expert_unscrews_the_cap_without_dislocating_the_bottle(variant: str, seed: int) -> None:
    r = _run(_config(variant, seed))
    assert r.success, r.reason
    assert r.info["variant"] == variant
    assert r.metrics["dislocated"] == 0.0
    assert r.metrics["rotation_deg"] >= 360.0
    assert r.metrics["cap_lift_m"] > 0.02  # lifted clear off the neck
    assert "lifted" in r.reason, r.reason


def test_a_detached_cap_below_its_seat_reads_dropped_not_lifted() -> None:
    assert detached_reason(372.4, 0.031) == "cap unscrewed (372 deg) and lifted 3.1 cm"
    assert detached_reason(365.0, 0.0) == "cap unscrewed (365 deg) and lifted 0.0 cm"
    # a cap let go off the thread falls past the neck: a negative height reads as a drop
    assert detached_reason(361.0, -0.108) == "cap unscrewed (361 deg) and dropped 10.8 cm below its seat"


class _LiftTooEarly:
    """Grips like the expert, then squeezes hard and lifts instead of twisting."""

    def __init__(self, inner: Policy) -> None:
        assert isinstance(inner, CapExpert)
        self.inner = inner
        self.name = "lift-too-early"
        self.inline = True

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def predict(self, obs: Observation) -> ActionChunk:
        inner = self.inner
        if inner.phase == Phase.TWIST:
            inner._lift(obs)
        chunk = inner.predict(obs)
        if inner.phase == Phase.LIFT:
            chunk.gripper_deltas[0] = -0.002  # over-grip
        return chunk


@pytest.mark.slow
def test_over_gripping_and_lifting_a_screwed_cap_lifts_the_bottle() -> None:
    r = _run(_config("cap-4cm", 3), wrap=_LiftTooEarly)
    assert not r.success
    assert r.metrics["dislocated"] == 1.0
    assert r.reason.startswith("bottle lifted")
    assert r.metrics["unscrewed"] == 0.0
