"""Calligraphy expert: its z-deformation channel, the wrist pose, scene localisation from the
global depth, and seeded episodes (training range, the out-of-range low platform, an online
platform shift).

The episode tests run the whole service in lockstep. They relax the watchdog's wall-clock
limits (device-call timeout, camera staleness): on a shared CI machine a loaded CPU makes those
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
from hw.registry import BuildContext, build_hal
from hw.sim.scene import GripperGeometry
from hw.sim.world import SimWorld
from hw.types import ArmState, RGBDFrame, RobotMode, SafetyMode
from vista_rt.app import run_episodes
from vista_rt.config import Config
from vista_rt.policy.base import CameraView, Observation
from vista_rt.policy.calligraphy_expert import (
    CalligraphyExpert,
    CalligraphyParams,
    finger_direction,
    writing_orientation,
    z_deformation,
)
from vista_rt.runtime.service import EpisodeResult
from vista_rt.tasks.calligraphy import HANDLE_LEN, CalligraphyOptions, CalligraphyScene

HOME = np.array([0.0, -0.30, 0.25, math.pi, 0.0, 0.0])


def test_z_deformation_is_the_outer_half_of_both_dz_channels() -> None:
    vdf = np.zeros((16, 4), dtype=np.float32)
    vdf[:, 0] = vdf[:, 2] = 0.003  # squeezing (x) does not count
    vdf[8:, 1] = 0.002
    vdf[8:, 3] = 0.001
    vdf[:8, 1] = 0.05  # the root half does not count either
    assert z_deformation(vdf) == pytest.approx(0.0015)


def test_writing_pose_holds_the_fingers_level_and_the_handle_axis_vertical() -> None:
    from hw.interp import rotvec_to_matrix

    yaw = math.radians(20.0)
    R_tcp = rotvec_to_matrix(writing_orientation(yaw))
    R_g = R_tcp @ GripperGeometry(n_links=8, finger_length=0.08).T_tcp_groot[:3, :3]
    assert R_g[:, 1] == pytest.approx(finger_direction(yaw), abs=1e-9)  # fingers (G y): level, 20 deg off +x
    assert R_g[:, 2] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)  # G z up: the handle's axis


# ---------------------------------------------------------------------- localisation


class _Clock:
    def now(self) -> float:
        return 0.0


def _observation(world: SimWorld, hal: Any) -> Observation:
    cam = hal.cameras["global"]
    color, depth = world.render("global")
    frame = RGBDFrame(seq=0, t_host=0.0, t_device=0.0, color=color, depth=depth, serial="sim")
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
    view = CameraView(frame=frame, K=cam.intrinsics.matrix(), T_parent_cam=cam.extrinsics.matrix, parent="base")
    return Observation(
        t=0.0,
        arm=[arm],
        gripper=[],
        perception=[],
        vdf_window=np.zeros((1, 16, 4)),
        c_window=np.zeros(1),
        cameras={"global": view},
    )


@pytest.mark.parametrize("variant", ["brush-8mm-15mm@h4", "brush-12mm-25mm@h-2", "brush-6mm-20mm@h1"])
def test_brush_and_paper_are_located_from_the_global_depth(variant: str) -> None:
    scene = CalligraphyScene([variant], CalligraphyOptions())
    ctx = BuildContext(config=HalConfig(), clock=_Clock(), lockstep=True, seed=5)
    ctx.shared["sim_elements"] = [scene.element()]
    hal = build_hal(ctx)
    world = ctx.shared["sim_world"]
    assert isinstance(world, SimWorld)
    try:
        est = CalligraphyExpert(CalligraphyParams()).locate(_observation(world, hal))
        assert est is not None
        brush = scene.brush_position(world)
        tip = world.data.site_xpos[scene.ids["tip_site"], 2]
        assert np.linalg.norm(est.handle_xy - brush[:2]) < 0.003
        assert est.handle_top == pytest.approx(brush[2] + HANDLE_LEN, abs=0.003)
        assert -0.002 < est.tip_z - tip < 0.011  # the thin tip is seen a little high, never low
        assert est.paper_z == pytest.approx(scene.paper_z(), abs=0.002)
        assert np.linalg.norm(est.paper_center - np.array(scene.platform_xy)) < 0.008
        assert est.handle_width == pytest.approx(scene.variant.diameter, abs=0.004)
    finally:
        world.close()


# ---------------------------------------------------------------------- episodes


def _config(variants: list[str], episodes: int, seed: int, disturbance: str | None = None) -> Config:
    return Config.model_validate(
        {
            "recorder": {"enabled": False},
            "policy": {"name": "expert"},  # not the shipped learned policy: these tests are about the expert
            "hal": {"cameras": {"wrist": None}},
            "runtime": {"staleness": {"camera": 1.0}, "watchdog": {"device_timeout_s": 2.0}},
            "task": {"name": "calligraphy", "variants": variants, "disturbance": disturbance},
            "episodes": episodes,
            "seed": seed,
        }
    )


def _run(cfg: Config) -> list[EpisodeResult]:
    return asyncio.run(run_episodes(cfg)).results


def _assert_written(r: EpisodeResult, sqi_min: float = 0.8) -> None:
    m = r.metrics
    assert r.success, f"{r.info.get('variant')}: {r.reason}"
    assert m["hsr"] == 1.0 and m["wsr"] == 1.0
    assert m["stroke_length_mm"] > 75.0
    assert 2.0 < m["stroke_width_mm"] < 6.0
    assert m["sqi"] >= sqi_min
    assert r.sim_time_s < 11.5  # inside the default 12 s time limit


@pytest.mark.slow
def test_expert_writes_a_stroke_over_the_training_range() -> None:
    results = _run(_config(["seen"], episodes=3, seed=11))
    assert len(results) == 3
    for r in results:
        _assert_written(r)
        assert r.metrics["compression_mm"] > 0.5  # the tuft was pressed, the stroke is not a graze
    assert len({r.info["variant"] for r in results}) > 1


@pytest.mark.slow
def test_expert_finds_the_out_of_range_low_platform_by_feel() -> None:
    (r,) = _run(_config(["brush-10mm-25mm@h-2"], episodes=1, seed=21))
    _assert_written(r)


@pytest.mark.slow
def test_expert_keeps_writing_while_the_platform_moves() -> None:
    cfg = _config(["brush-12mm-15mm@h2", "brush-8mm-25mm@h3"], episodes=2, seed=31, disturbance="platform-shift")
    results = _run(cfg)
    shifts = {r.info["shift_mm"] for r in results}
    assert shifts <= {"+10.0", "-10.0"} and len(shifts) >= 1  # the platform really moved by 1 cm
    for r in results:
        assert r.info["disturbance"] == "platform-shift"
        _assert_written(r)
