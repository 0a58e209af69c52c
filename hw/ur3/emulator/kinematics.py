"""UR3 kinematics for the emulator: DH forward kinematics and a damped least-squares IK step.

The emulated TCP pose is the model's truth (it follows the servo target through the rate
limiter); the joint angles are solved from it so that ``actual_q`` is consistent with
``actual_TCP_pose`` for consumers that read both.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from hw.types import FloatArray

# Universal Robots' published DH parameters of the UR3 (CB3 and e-Series share them).
DH_D = np.array([0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819])
DH_A = np.array([0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
REACH = 0.50  # m, UR3 working radius around the shoulder
SHOULDER = np.array([0.0, 0.0, DH_D[0]])

# Elbow-up, tool pointing down, shoulder turned towards -y (the sim's home region).
Q_SEED = np.array([np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])


def _frames(q: FloatArray) -> list[FloatArray]:
    out = [np.eye(4)]
    t = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        a = np.array(
            [
                [ct, -st * ca, st * sa, DH_A[i] * ct],
                [st, ct * ca, -ct * sa, DH_A[i] * st],
                [0.0, sa, ca, DH_D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        t = t @ a
        out.append(t)
    return out


def forward(q: FloatArray) -> FloatArray:
    """Flange pose ``[x, y, z, rx, ry, rz]`` of joint angles ``q``."""
    t = _frames(np.asarray(q, dtype=np.float64))[-1]
    return np.concatenate([t[:3, 3], Rotation.from_matrix(t[:3, :3]).as_rotvec()])


def _log_so3(r: FloatArray) -> FloatArray:
    """Rotation vector of a rotation matrix (small-angle safe; the IK error is small)."""
    w = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = float(np.linalg.norm(w))
    c = 0.5 * (float(np.trace(r)) - 1.0)
    if s < 1e-12:
        return np.zeros(3) if c > 0 else Rotation.from_matrix(r).as_rotvec()
    out: FloatArray = w * (np.arctan2(s, c) / s)
    return out


def ik_step(q: FloatArray, pose: FloatArray, iterations: int = 2, damping: float = 0.02) -> FloatArray:
    """Move ``q`` towards joint angles whose flange pose is ``pose`` (damped least squares)."""
    q = np.asarray(q, dtype=np.float64).copy()
    target_rot = Rotation.from_rotvec(pose[3:6]).as_matrix()
    for _ in range(iterations):
        frames = _frames(q)
        end = frames[-1]
        err = np.empty(6)
        err[:3] = pose[:3] - end[:3, 3]
        err[3:] = _log_so3(target_rot @ end[:3, :3].T)
        if float(np.linalg.norm(err)) < 1e-7:
            break
        jac = np.empty((6, 6))
        for i in range(6):
            z = frames[i][:3, 2]
            jac[:3, i] = np.cross(z, end[:3, 3] - frames[i][:3, 3])
            jac[3:, i] = z
        lhs = jac @ jac.T + (damping**2) * np.eye(6)
        q += jac.T @ np.linalg.solve(lhs, err)
    return q


def solve(pose: FloatArray, seed: FloatArray = Q_SEED, iterations: int = 200) -> FloatArray:
    """Joint angles reaching ``pose`` from ``seed`` (for the home configuration)."""
    q = np.asarray(seed, dtype=np.float64).copy()
    for _ in range(iterations):
        q = ik_step(q, pose, iterations=1, damping=0.01)
    return q


def reachable(pose: FloatArray) -> bool:
    return float(np.linalg.norm(np.asarray(pose[:3]) - SHOULDER)) <= REACH
