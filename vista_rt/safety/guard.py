"""The safety guard: the only way a command reaches an actuator.

Every arm and gripper command passes :class:`SafetyGuard`, which returns a :class:`Verdict`:
either an :class:`hw.commands.Approved` command (possibly clamped, with the reasons listed) or
a rejection. This module claims the guard key of :mod:`hw.commands` at import; a test makes
sure no other library module does, so devices that call ``require_approved`` accept nothing
that bypassed these checks. A trip latches: the guard bumps its approval epoch (devices then
refuse commands approved before the trip, even ones already in flight) and rejects everything
until an operator clears it.

Arm checks, in order (clamp reason in brackets):

1. reject non-finite values, an empty list, a non-finite measured pose, non-increasing times;
2. drop waypoints with ``t <= now`` [``late``] (reject if none is left);
3. clamp positions into the workspace box [``workspace``];
4. per segment (measured pose at ``now`` -> first waypoint, then waypoint -> waypoint):
   angular speed: slerp the orientation back toward the previous one [``angular_speed``];
   linear speed: shorten the displacement toward the previous point [``speed``];
   acceleration ``|v_k - v_{k-1}| / ((dt_{k-1} + dt_k) / 2)`` between consecutive segments:
   move the point along the line from the constant-velocity extrapolation
   ``p_{k-1} + v_{k-1} dt_k`` to the speed-clamped target, as far toward the target as the
   limit allows [``accel``]. This keeps the speed limit (a convex combination of two
   admissible velocities) and, when the measured pose is inside the box, the box. If no point
   on that line is inside the box, the command ends at the previous waypoint [``truncated``];
   the arm's own rate limiter brings it to rest there.

If the measured pose is outside the workspace (the arm was pushed, or starts outside), a
waypoint may lie outside the box, but never farther out on any axis than the point before it:
the path leads back in at limited speed [``outside_workspace``]. Limits are applied with a
relative margin of 1e-9 so that the velocities recomputed from the approved poses satisfy
them despite rounding.

Gripper checks: reject non-finite target or measured width (or a non-positive speed/force
request); clamp the width into the device range [``width_range``], the step
``|target - measured|`` to ``max_gripper_increment`` [``increment``], the force to
``min(max_gripper_force, device max)`` [``force``] and the speed to the device max
[``speed``]. When ``E_spatial > max_deformation_energy``, or the energy is unknown (NaN:
perception lost), closing further is refused: the target becomes the measured width
[``energy``]; opening stays allowed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
import structlog

from hw.commands import Approved, EpochSource, claim_guard_key
from hw.interfaces import ServoCommand
from hw.interp import quat_conj, quat_from_rotvec, quat_mul, rotvec_from_quat
from hw.types import ArmLimits, ArmState, FloatArray, GripperCommand, GripperState, Waypoint
from vista_rt.config import SafetyConfig

log = structlog.get_logger(__name__)

_KEY = claim_guard_key()
_MARGIN = 1.0 - 1e-9

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Verdict(Generic[T]):
    """The guard's answer: ``approved`` (None when rejected), clamp reasons, reject reason."""

    approved: Approved[T] | None
    clamps: tuple[str, ...] = ()
    reject: str | None = None

    @property
    def ok(self) -> bool:
        return self.approved is not None

    @property
    def command(self) -> T | None:
        return None if self.approved is None else self.approved.command


class SafetyGuard:
    def __init__(
        self,
        cfg: SafetyConfig,
        arm_limits: ArmLimits,
        gripper_range: tuple[float, float],
        gripper_max_speed: float,
        gripper_max_force: float,
    ) -> None:
        lo, hi = (float(v) for v in gripper_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
            raise ValueError(f"gripper_range must be finite (min, max) with 0 <= min < max, got {gripper_range!r}")
        for what, v in (("gripper_max_speed", gripper_max_speed), ("gripper_max_force", gripper_max_force)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{what} must be a finite number > 0, got {v!r}")
        self.cfg = cfg
        self.arm_limits = arm_limits
        self.gripper_range = (lo, hi)
        self.gripper_max_speed = float(gripper_max_speed)
        self.gripper_max_force = float(gripper_max_force)
        self._box_lo = np.array(cfg.workspace.min, dtype=np.float64)
        self._box_hi = np.array(cfg.workspace.max, dtype=np.float64)
        # never exceed the arm's own limits either
        self._v_max = min(cfg.max_tcp_speed, arm_limits.max_tcp_speed) * _MARGIN
        self._a_max = min(cfg.max_tcp_accel, arm_limits.max_tcp_accel) * _MARGIN
        self._w_max = min(cfg.max_tcp_angular_speed, arm_limits.max_tcp_angular_speed) * _MARGIN
        self._epoch = EpochSource()
        self._trip_reason: str | None = None

    # ------------------------------------------------------------------ trip latch
    @property
    def epoch_source(self) -> EpochSource:
        return self._epoch

    @property
    def epoch(self) -> int:
        return self._epoch.epoch

    @property
    def tripped(self) -> bool:
        return self._trip_reason is not None

    @property
    def trip_reason(self) -> str | None:
        return self._trip_reason

    def trip(self, reason: str) -> None:
        """Latch a trip: bump the epoch (outstanding approvals die) and reject from now on.

        A second trip while latched keeps the first reason (it is the cause) and is logged.
        """
        if self._trip_reason is not None:
            log.warning("guard.trip_again", reason=reason, latched_reason=self._trip_reason)
            return
        self._trip_reason = reason or "unspecified"
        epoch = self._epoch.bump(_KEY)
        log.error("guard.trip", reason=self._trip_reason, epoch=epoch)

    def clear(self, operator: str) -> None:
        """Explicit operator action that releases the latch."""
        if not operator or not operator.strip():
            raise ValueError("clearing the safety guard needs the operator's name (a non-empty string)")
        log.warning("guard.clear", operator=operator, reason=self._trip_reason, epoch=self._epoch.epoch)
        self._trip_reason = None

    def _approve(self, cmd: T) -> Approved[T]:
        return Approved(cmd, epoch=self._epoch.epoch, source=self._epoch, _key=_KEY)

    def _reject(self, what: str, reason: str) -> Verdict[T]:
        log.warning("guard.reject", command=what, reason=reason)
        return Verdict(approved=None, clamps=(), reject=reason)

    # ------------------------------------------------------------------ arm
    def approve_arm(self, waypoints: Sequence[Waypoint], measured: ArmState, now: float) -> Verdict[ServoCommand]:
        if self._trip_reason is not None:
            return self._reject("arm", f"guard tripped: {self._trip_reason}")
        if len(waypoints) == 0:
            return self._reject("arm", "empty waypoint list")
        if not math.isfinite(now):
            return self._reject("arm", f"non-finite clock time {now!r}")
        p0 = np.asarray(measured.tcp_pose, dtype=np.float64).reshape(-1)
        if p0.shape != (6,) or not np.all(np.isfinite(p0)):
            return self._reject("arm", "measured TCP pose is not 6 finite numbers")
        try:
            ts = np.array([float(w.t) for w in waypoints], dtype=np.float64)
            poses = np.stack([np.asarray(w.pose, dtype=np.float64).reshape(6) for w in waypoints])
        except (TypeError, ValueError):
            return self._reject("arm", "waypoint poses must be 6 numbers [x, y, z, rx, ry, rz]")
        if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(poses))):
            return self._reject("arm", "non-finite waypoint time or pose")
        clamps: list[str] = []
        future = ts > now
        if not future.any():
            return self._reject("arm", "every waypoint is at or before the current time")
        if not future.all():
            clamps.append("late")
            ts, poses = ts[future], poses[future].copy()
        if ts.shape[0] > 1 and np.any(np.diff(ts) <= 0):
            return self._reject("arm", "waypoint times must strictly increase")

        pos = poses[:, :3]
        clipped = np.clip(pos, self._box_lo, self._box_hi)
        if np.any(clipped != pos):
            clamps.append("workspace")
        # The first segment starts where and when the arm was measured (the state is up to a
        # tick old), not at ``now``: that is the time the arm has to cover the distance.
        t_meas = float(measured.t_host)
        t_start = t_meas if math.isfinite(t_meas) and t_meas <= now else now
        out_pos, out_rot, n_keep = self._limit_path(p0, ts, t_start, clipped, poses[:, 3:], clamps)
        out = tuple(Waypoint(t=float(ts[i]), pose=np.concatenate([out_pos[i], out_rot[i]])) for i in range(n_keep))
        return Verdict(approved=self._approve(ServoCommand(waypoints=out)), clamps=_dedup(clamps))

    def _limit_path(
        self,
        p0: FloatArray,
        ts: FloatArray,
        now: float,
        pos_des: FloatArray,
        rot_des: FloatArray,
        clamps: list[str],
    ) -> tuple[FloatArray, FloatArray, int]:
        n = ts.shape[0]
        out_pos = np.empty((n, 3))
        out_rot = np.empty((n, 3))
        prev_p = p0[:3].copy()
        prev_r = quat_from_rotvec(p0[3:])  # unit quaternions [w, x, y, z]
        prev_v: FloatArray | None = None
        prev_dt = 0.0
        t_prev = now
        lo, hi = self._box_lo, self._box_hi
        for k in range(n):
            dt = float(ts[k] - t_prev)
            # the admissible box: the workspace, widened to contain the previous point
            b_lo = np.minimum(lo, prev_p)
            b_hi = np.maximum(hi, prev_p)
            if np.any(prev_p < lo) or np.any(prev_p > hi):
                clamps.append("outside_workspace")
            # orientation: angular speed
            r_des = quat_from_rotvec(rot_des[k])
            r_err = rotvec_from_quat(quat_mul(r_des, quat_conj(prev_r)))
            angle = _norm3(r_err)
            if angle > self._w_max * dt:
                clamps.append("angular_speed")
                r_new = quat_mul(quat_from_rotvec(r_err * (self._w_max * dt / angle)), prev_r)
            else:
                r_new = r_des
            # position: speed toward the (box-clamped) target
            disp = pos_des[k] - prev_p
            dist = _norm3(disp)
            if dist > self._v_max * dt:
                clamps.append("speed")
                disp = disp * (self._v_max * dt / dist)
            v_des = disp / dt
            if prev_v is not None:
                h = 0.5 * (prev_dt + dt)
                dv = _norm3(v_des - prev_v)
                lam = 1.0 if dv <= self._a_max * h else self._a_max * h / dv
                if lam < 1.0:
                    clamps.append("accel")
                    extrap = prev_p + prev_v * dt
                    target = prev_p + disp
                    if lam < _box_entry(extrap, target, b_lo, b_hi):
                        clamps.append("truncated")
                        return out_pos, out_rot, k
                    v_des = (1.0 - lam) * prev_v + lam * v_des
            p_new = np.clip(prev_p + v_des * dt, b_lo, b_hi)
            out_pos[k] = p_new
            out_rot[k] = rotvec_from_quat(r_new)
            prev_v = (p_new - prev_p) / dt
            prev_p, prev_r, prev_dt, t_prev = p_new, r_new, dt, float(ts[k])
        return out_pos, out_rot, n

    # ------------------------------------------------------------------ gripper
    def approve_gripper(
        self,
        target_width: float,
        measured: GripperState,
        energy: float,
        speed: float | None = None,
        force: float | None = None,
    ) -> Verdict[GripperCommand]:
        if self._trip_reason is not None:
            return self._reject("gripper", f"guard tripped: {self._trip_reason}")
        target = float(target_width)
        width = float(measured.width)
        if not math.isfinite(target):
            return self._reject("gripper", f"non-finite target width {target_width!r}")
        if not math.isfinite(width):
            return self._reject("gripper", f"non-finite measured width {measured.width!r}")
        for what, v in (("speed", speed), ("force", force)):
            if v is not None and not (math.isfinite(v) and v > 0):
                return self._reject("gripper", f"requested {what} must be a finite number > 0, got {v!r}")
        clamps: list[str] = []
        lo, hi = self.gripper_range
        if not lo <= target <= hi:
            clamps.append("width_range")
            target = min(max(target, lo), hi)
        inc = self.cfg.max_gripper_increment
        if abs(target - width) > inc:
            clamps.append("increment")
            target = width + math.copysign(inc, target - width)
        energy_f = float(energy)
        over = not math.isfinite(energy_f) or energy_f > self.cfg.max_deformation_energy
        if over and target < width:
            clamps.append("energy")
            target = width
        if not lo <= target <= hi:  # only when the measured width itself is outside the range
            clamps.append("width_range")
            target = min(max(target, lo), hi)
        force_max = min(self.cfg.max_gripper_force, self.gripper_max_force)
        f = force_max if force is None else float(force)
        if f > force_max:
            clamps.append("force")
            f = force_max
        s = self.gripper_max_speed if speed is None else float(speed)
        if s > self.gripper_max_speed:
            clamps.append("speed")
            s = self.gripper_max_speed
        cmd = GripperCommand(width=target, speed=s, force=f)
        return Verdict(approved=self._approve(cmd), clamps=_dedup(clamps))


def _box_entry(a: FloatArray, b: FloatArray, lo: FloatArray, hi: FloatArray) -> float:
    """Smallest ``lam`` in [0, 1] with ``(1 - lam) a + lam b`` inside the box (``b`` is inside)."""
    lam = 0.0
    for j in range(3):
        if a[j] > hi[j] and a[j] > b[j]:
            lam = max(lam, (a[j] - hi[j]) / (a[j] - b[j]))
        elif a[j] < lo[j] and a[j] < b[j]:
            lam = max(lam, (lo[j] - a[j]) / (b[j] - a[j]))
    return lam


def _norm3(v: FloatArray) -> float:
    return math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))


def _dedup(items: list[str]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(items))
