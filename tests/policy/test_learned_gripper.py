"""Relative vs absolute gripper actions at the command tick, through the real safety guard."""

from __future__ import annotations

import numpy as np
import pytest

from hw.types import ArmLimits, GripperState
from vista_rt.config import SafetyConfig
from vista_rt.policy.base import ActionChunk
from vista_rt.runtime.service import gripper_request
from vista_rt.safety.guard import SafetyGuard

CFG = SafetyConfig()  # max_gripper_increment 4 mm, max_deformation_energy 12 mm
RANGE = (0.0, 0.085)


def guard() -> SafetyGuard:
    return SafetyGuard(CFG, ArmLimits(), RANGE, 0.1, 40.0)


def measured(width: float) -> GripperState:
    return GripperState(t_host=0.0, t_device=0.0, width=width, speed=0.0, force=0.0, moving=False)


def chunk(deltas: list[float], targets: list[float] | None = None) -> ActionChunk:
    k = len(deltas)
    return ActionChunk(t0=0.0, dt=0.05, arm_poses=np.zeros((k, 6)), gripper_deltas=deltas, gripper_targets=targets)


def approve(c: ActionChunk, i: int, width: float, energy: float = 0.0) -> float:
    request, _ = gripper_request(c, i, width)
    v = guard().approve_gripper(request, measured(width), energy)
    assert v.approved is not None
    return v.approved.command.width


def test_relative_increment_is_superposed_onto_the_measured_width() -> None:
    c = chunk([-0.002, 0.003])
    assert gripper_request(c, 0, 0.040) == pytest.approx((0.038, -0.002))
    # the same increment lands on whatever opening is measured at execution
    assert approve(c, 0, 0.031) == pytest.approx(0.029)
    assert approve(c, 1, 0.031) == pytest.approx(0.034)


def test_absolute_target_is_used_as_is() -> None:
    c = chunk([0.0, 0.0], targets=[0.038, 0.020])
    assert gripper_request(c, 0, 0.040) == pytest.approx((0.038, -0.002))
    # the same target whatever the opening: the increment it means depends on the measurement
    assert gripper_request(c, 0, 0.036) == pytest.approx((0.038, 0.002))
    assert approve(c, 0, 0.036) == pytest.approx(0.038)


def test_both_are_clamped_by_the_guard() -> None:
    rel = chunk([-0.010])
    ab = chunk([0.0], targets=[0.030])
    # the per-command increment limit (4 mm) applies to both
    assert approve(rel, 0, 0.040) == pytest.approx(0.036)
    assert approve(ab, 0, 0.040) == pytest.approx(0.036)
    # the width range: an absolute target beyond full opening, a relative step past it
    assert approve(chunk([0.0], targets=[0.2]), 0, 0.084) == pytest.approx(0.085)
    assert approve(chunk([0.003]), 0, 0.084) == pytest.approx(0.085)
    # beyond the deformation-energy limit neither may close further
    assert approve(rel, 0, 0.040, energy=0.02) == pytest.approx(0.040)
    assert approve(ab, 0, 0.040, energy=0.02) == pytest.approx(0.040)
    assert approve(chunk([0.0], targets=[0.043]), 0, 0.040, energy=0.02) == pytest.approx(0.043)


def test_targets_must_match_the_chunk_length() -> None:
    with pytest.raises(ValueError, match="2 arm poses but 1 gripper targets"):
        chunk([0.0, 0.0], targets=[0.03])
    c = chunk([0.0, 0.0, 0.0], targets=[0.01, 0.02, 0.03]).drop_before(2)
    assert c.t0 == pytest.approx(0.1) and c.gripper_targets is not None and list(c.gripper_targets) == [0.03]
