"""UR3 analytic inverse kinematics."""

from __future__ import annotations

import numpy as np

from hw.interp import pose_to_matrix
from hw.sim import kinematics
from hw.sim.scene import GripperGeometry


def test_every_solution_reaches_the_pose() -> None:
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 6)
        T = kinematics.forward(q)
        sols = kinematics.inverse_all(T)
        assert sols
        for s in sols:
            np.testing.assert_allclose(kinematics.forward(s), T, atol=1e-8)
        near = kinematics.inverse_nearest(T, q)
        assert near is not None
        np.testing.assert_allclose(near, q, atol=1e-6)


def test_workspace_is_reachable_and_joints_are_continuous() -> None:
    g = GripperGeometry(n_links=8, finger_length=0.08)
    prev = None
    path = [(0.0, z) for z in np.linspace(0.30, 0.0, 31)] + [(x, 0.0) for x in np.linspace(0.0, 0.12, 13)]
    for x, z in path:  # 1 cm steps
        flange = pose_to_matrix(np.array([x, -0.30, z, np.pi, 0.0, 0.0])) @ g.T_tcp_flange
        q = kinematics.inverse_nearest(flange, prev)
        assert q is not None, (x, z)
        if prev is not None:
            assert np.abs(q - prev).max() < 0.2
        prev = q


def test_out_of_reach_is_none() -> None:
    assert kinematics.inverse_nearest(pose_to_matrix(np.array([2.0, 0.0, 0.2, np.pi, 0, 0])), None) is None
