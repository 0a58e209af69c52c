"""Timestamped TCP pose interpolation and TCP speed/acceleration limiting.

Used by every arm backend: the simulator evaluates it at the controller rate, the UR3 backend
before each ``servoL``. Commands arrive as waypoints stamped with the clock time at which they
should be reached (diffusion_policy's pose-trajectory idea); the rate limiter then bounds the
setpoint's linear/angular speed and acceleration so that any target, even a far or stale one,
is approached smoothly and ends at rest.

Rotation math is plain numpy on unit quaternions (w, x, y, z): scipy's ``Rotation`` costs
~100 µs per call, too much for a 500 Hz loop.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence

import numpy as np

from hw.types import ArmLimits, FloatArray, Waypoint


def quat_from_rotvec(rv: FloatArray) -> FloatArray:
    angle = math.sqrt(float(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2]))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * rv[0], 0.5 * rv[1], 0.5 * rv[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), rv[0] * s, rv[1] * s, rv[2] * s])


def rotvec_from_quat(q: FloatArray) -> FloatArray:
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    if w < 0:  # shortest representation, angle in [0, pi]
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])
    angle = 2.0 * math.atan2(n, w)
    return np.array([x, y, z]) * (angle / n)


def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: FloatArray) -> FloatArray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_slerp(q0: FloatArray, q1: FloatArray, a: float) -> FloatArray:
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1 = -q1
        d = -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        out: FloatArray = q / np.linalg.norm(q)
        return out
    theta = math.acos(min(1.0, d))
    s = math.sin(theta)
    out = (math.sin((1.0 - a) * theta) / s) * q0 + (math.sin(a * theta) / s) * q1
    return out


def rotvec_to_matrix(rv: FloatArray) -> FloatArray:
    w, x, y, z = quat_from_rotvec(np.asarray(rv, dtype=np.float64))
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)],
        ]
    )


def matrix_to_rotvec(m: FloatArray) -> FloatArray:
    m = np.asarray(m, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    return rotvec_from_quat(q / np.linalg.norm(q))


def pose_to_matrix(pose: FloatArray) -> FloatArray:
    """``[x, y, z, rx, ry, rz]`` (rotation vector) to a 4x4 homogeneous matrix."""
    p = np.asarray(pose, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = rotvec_to_matrix(p[3:6])
    out[:3, 3] = p[:3]
    return out


def matrix_to_pose(matrix: FloatArray) -> FloatArray:
    m = np.asarray(matrix, dtype=np.float64)
    return np.concatenate([m[:3, 3], matrix_to_rotvec(m[:3, :3])])


def _check_pose(pose: FloatArray, what: str) -> FloatArray:
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be 6 finite numbers [x, y, z, rx, ry, rz], got {pose!r}")
    return p


class PoseInterpolator:
    """Piecewise-linear position and slerp rotation between timestamped poses."""

    def __init__(self) -> None:
        self._t: list[float] = [0.0]
        self._poses: list[FloatArray] = [np.zeros(6)]
        self._quats: list[FloatArray] = [np.array([1.0, 0.0, 0.0, 0.0])]

    def seed(self, t: float, pose: FloatArray) -> None:
        """Hold ``pose`` from ``t`` on, forgetting every queued waypoint."""
        p = _check_pose(pose, "seed pose")
        self._t = [float(t)]
        self._poses = [p]
        self._quats = [quat_from_rotvec(p[3:])]

    clear = seed

    @property
    def end_time(self) -> float:
        return self._t[-1]

    @property
    def waypoint_count(self) -> int:
        return len(self._t)

    def schedule(self, waypoints: Sequence[Waypoint], now: float) -> int:
        """Merge new waypoints; returns how many were kept.

        Waypoints at or before ``now`` are dropped (late). The trajectory is kept up to ``now``
        and up to the first new waypoint's time; everything queued after that is replaced.
        """
        new = sorted((w for w in waypoints if w.t > now), key=lambda w: w.t)
        if not new:
            return 0
        start = max(now, self._t[0])
        keep_t = [start]
        keep_p = [self.sample(start)]
        first = new[0].t
        for t, p in zip(self._t, self._poses, strict=True):
            if start < t < first:
                keep_t.append(t)
                keep_p.append(p)
        for w in new:
            if w.t > keep_t[-1]:
                keep_t.append(float(w.t))
                keep_p.append(_check_pose(w.pose, "waypoint pose"))
        self._t, self._poses = keep_t, keep_p
        self._quats = [quat_from_rotvec(p[3:]) for p in keep_p]
        return len(new)

    def sample(self, t: float) -> FloatArray:
        ts = self._t
        if t <= ts[0] or len(ts) == 1:
            return self._poses[0].copy()
        if t >= ts[-1]:
            return self._poses[-1].copy()
        i = bisect_right(ts, t) - 1
        t0, t1 = ts[i], ts[i + 1]
        a = (t - t0) / (t1 - t0)
        p0, p1 = self._poses[i], self._poses[i + 1]
        out = np.empty(6)
        out[:3] = (1.0 - a) * p0[:3] + a * p1[:3]
        out[3:] = rotvec_from_quat(quat_slerp(self._quats[i], self._quats[i + 1], a))
        return out


class RateLimiter:
    """Bounds a setpoint's TCP linear and angular speed and acceleration.

    Each axis group (translation, rotation) is a 1-D trapezoidal tracker along the remaining
    error: it accelerates toward the target, cruises at the speed limit, and brakes so that it
    stops at the target (speed <= sqrt(2 * a * distance)).
    """

    def __init__(self, limits: ArmLimits, dt: float) -> None:
        if dt <= 0:
            raise ValueError(f"rate limiter dt must be positive, got {dt}")
        self.limits = limits
        self.dt = float(dt)
        self._pose = np.zeros(6)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._vel = np.zeros(6)

    @property
    def pose(self) -> FloatArray:
        return self._pose.copy()

    @property
    def velocity(self) -> FloatArray:
        return self._vel.copy()

    def reset(self, pose: FloatArray) -> None:
        self._pose = _check_pose(pose, "rate limiter pose").copy()
        self._q = quat_from_rotvec(self._pose[3:])
        self._vel = np.zeros(6)

    def step(self, target: FloatArray) -> FloatArray:
        tgt = _check_pose(target, "rate limiter target")
        dt = self.dt
        lim = self.limits
        err = tgt[:3] - self._pose[:3]
        v_new = _track(err, self._vel[:3], lim.max_tcp_speed, lim.max_tcp_accel, dt)
        self._pose[:3] += v_new * dt
        self._vel[:3] = v_new
        # rotation error as the base-frame rotation vector from current to target
        q_t = quat_from_rotvec(tgt[3:])
        r_err = rotvec_from_quat(quat_mul(q_t, quat_conj(self._q)))
        w_new = _track(r_err, self._vel[3:], lim.max_tcp_angular_speed, lim.max_tcp_angular_accel, dt)
        q = quat_mul(quat_from_rotvec(w_new * dt), self._q)
        self._q = q / np.linalg.norm(q)
        self._pose[3:] = rotvec_from_quat(self._q)
        self._vel[3:] = w_new
        return self._pose.copy()


def _track(err: FloatArray, vel: FloatArray, v_max: float, a_max: float, dt: float) -> FloatArray:
    dist = math.sqrt(float(err[0] * err[0] + err[1] * err[1] + err[2] * err[2]))
    if dist < 1e-12:
        desired = np.zeros(3)
    else:
        # the speed that still allows stopping at the target, and no overshoot within one step
        v_stop = min(v_max, math.sqrt(2.0 * a_max * dist), dist / dt)
        desired = err * (v_stop / dist)
    dv = desired - vel
    n = math.sqrt(float(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]))
    max_dv = a_max * dt
    if n > max_dv:
        dv *= max_dv / n
    out: FloatArray = vel + dv
    return out
