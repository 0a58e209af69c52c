"""UR3 forward and analytic inverse kinematics (standard DH, base frame = the sim world frame).

The simulated arm moves its tool by a welded mocap body, so its joint positions are reported
as the UR3 would have them: the analytic inverse kinematics of the tool-flange pose, choosing
among the (up to) eight solutions the one nearest the previous joints, unwrapped to stay
continuous. The closed form follows Hawkins, "Analytic Inverse Kinematics for the Universal
Robots UR-5/UR-10 Arms" (2013), with the UR3's DH parameters.
"""

from __future__ import annotations

import math

import numpy as np

from hw.types import FloatArray

D1 = 0.1519
A2 = -0.24365
A3 = -0.21325
D4 = 0.11235
D5 = 0.08535
D6 = 0.0819
_D = (D1, 0.0, 0.0, D4, D5, D6)
_A = (0.0, A2, A3, 0.0, 0.0, 0.0)
_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


def dh_transform(i: int, theta: float) -> FloatArray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(_ALPHA[i]), math.sin(_ALPHA[i])
    return np.array(
        [
            [ct, -st * ca, st * sa, _A[i] * ct],
            [st, ct * ca, -ct * sa, _A[i] * st],
            [0.0, sa, ca, _D[i]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward(joints: FloatArray) -> FloatArray:
    """Flange pose (4x4) in the base frame."""
    out = np.eye(4)
    for i in range(6):
        out = out @ dh_transform(i, float(joints[i]))
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _rigid_inv(T: FloatArray) -> FloatArray:
    out = np.eye(4)
    R = T[:3, :3].T
    out[:3, :3] = R
    out[:3, 3] = -R @ T[:3, 3]
    return out


def inverse_all(flange: FloatArray) -> list[FloatArray]:
    """Every joint solution (angles in [-pi, pi)) that puts the flange at ``flange`` (4x4)."""
    T = np.asarray(flange, dtype=np.float64)
    sols: list[FloatArray] = []
    p05 = T @ np.array([0.0, 0.0, -D6, 1.0])
    r = math.hypot(p05[0], p05[1])
    if r < abs(D4) - 1e-12:
        return sols
    psi = math.atan2(p05[1], p05[0])
    phi = math.acos(max(-1.0, min(1.0, D4 / r)))
    for th1 in (psi + phi + math.pi / 2, psi - phi + math.pi / 2):
        s1, c1 = math.sin(th1), math.cos(th1)
        c5 = (T[0, 3] * s1 - T[1, 3] * c1 - D4) / D6
        if abs(c5) > 1.0 + 1e-9:
            continue
        acos5 = math.acos(max(-1.0, min(1.0, c5)))
        for th5 in (acos5, -acos5):
            s5 = math.sin(th5)
            if abs(s5) < 1e-9:
                th6 = 0.0  # wrist singularity: any th6 works, keep it at zero
            else:
                th6 = math.atan2(
                    (-T[0, 1] * s1 + T[1, 1] * c1) / s5,
                    (T[0, 0] * s1 - T[1, 0] * c1) / s5,
                )
            T01 = dh_transform(0, th1)
            T45 = dh_transform(4, th5)
            T56 = dh_transform(5, th6)
            T14 = _rigid_inv(T01) @ T @ _rigid_inv(T45 @ T56)
            p13 = T14 @ np.array([0.0, -D4, 0.0, 1.0]) - np.array([0.0, 0.0, 0.0, 1.0])
            n13 = math.hypot(p13[0], p13[1])
            c3 = (n13 * n13 - A2 * A2 - A3 * A3) / (2 * A2 * A3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            acos3 = math.acos(max(-1.0, min(1.0, c3)))
            for th3 in (acos3, -acos3):
                th2 = -math.atan2(p13[1], -p13[0]) + math.asin(max(-1.0, min(1.0, A3 * math.sin(th3) / n13)))
                T12 = dh_transform(1, th2)
                T23 = dh_transform(2, th3)
                T34 = _rigid_inv(T12 @ T23) @ T14
                th4 = math.atan2(T34[1, 0], T34[0, 0])
                sols.append(np.array([_wrap(v) for v in (th1, th2, th3, th4, th5, th6)]))
    return sols


def _elbow_height(q: FloatArray) -> float:
    return float((dh_transform(0, float(q[0])) @ dh_transform(1, float(q[1])))[2, 3])


def inverse_nearest(flange: FloatArray, previous: FloatArray | None) -> FloatArray | None:
    """The solution nearest ``previous`` (each joint unwrapped to within pi of it), or None
    when the pose is out of reach. Without ``previous``, the elbow-up solution (highest elbow)
    is taken, as a UR3 is normally set up."""
    sols = inverse_all(flange)
    if not sols:
        return None
    if previous is None:
        return max(sols, key=_elbow_height)
    ref = np.asarray(previous, dtype=np.float64)
    best: FloatArray | None = None
    best_cost = math.inf
    for q in sols:
        unwrapped = ref + (q - ref + math.pi) % (2 * math.pi) - math.pi
        cost = float(np.sum((unwrapped - ref) ** 2))
        if cost < best_cost:
            best, best_cost = unwrapped, cost
    return best
