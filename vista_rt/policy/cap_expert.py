"""Scripted cap-unscrewing expert: grip, twist while keeping the grip, release, turn back, repeat.

It uses only run-time observations: the global camera's depth (to find the cap on top of the
bottle), the measured TCP pose and gripper opening, and the VDF / energy / c_t from
perception. It never reads the cap's size, the thread or any other ground truth.

Three deformation channels of the fin-ray fingers drive it (VDF ``[dxL, dzL, dxR, dzR]``):

* **squeeze** ``s_x``: the mean in-plane (x) deformation along both fingers. Closing stops at
  contact (c_t > threshold), then the grip is squeezed into the band ``[grip_lo, grip_hi]``
  and held there while twisting: below the band (the grip is fading, the cap is about to
  slip) the gripper closes a little, above it (over-gripping: a grip that can carry the
  bottle lifts it off the table with the cap) it opens a little.
* **imbalance**: left minus right squeeze. The bottle stands free, so a grip that is off
  the cap's axis pushes it sideways, and the wrist's turn then drags it around; the expert
  shifts the TCP along the closing axis toward the finger that presses less (bilateral
  regulation from the VDF).
* **shear** ``s_z``: the out-of-plane (z) deformation of the fingertips, where they hold the
  cap. Twisting a cap that resists bends the fingertips sideways (the paper's z-axis
  deformation); a cap that turns freely does not. The fingertip lag at the end of a twist
  (``lag_gain * s_z / r``, r = half the measured opening) is subtracted from the wrist's turn
  to estimate how far the cap turned; the cap is off the thread when, while the wrist turns
  the gripped cap, the shear collapses after resisting, or never rises in a grip after
  earlier grips met resistance.

The first waypoint of every chunk lies ``lookahead_steps`` ticks ahead: the safety guard
measures a command's first segment from the arm state read at the start of the tick, and one
tick of lookahead would cap the wrist at about half the guard's angular speed limit.

Phases::

  LOCATE   top and centre of the highest thing on the table, from the global depth cloud
  APPROACH above the cap, fingers open
  DESCEND  fingertips ``grasp_depth`` below the cap top
  CLOSE    close by increments until c_t > contact_threshold
  SQUEEZE  small increments until s_x reaches the grip band
  TWIST    turn the wrist counter-clockwise (seen from above) by ``twist_angle``, rising by the
           nominal thread pitch, holding the grip band and centring the grip; watch the shear
  RELEASE  open by ``release_gap``
  RETURN   turn the wrist back to the start angle; then CLOSE again
  LIFT     the cap is free (see shear), or the estimated rotation reached ``max_turns`` or
           ``max_grips``: keep the grip and lift
  HOLD     wait ``hold_s``, then report done
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import structlog

from hw.interp import matrix_to_rotvec, rotvec_to_matrix
from hw.types import FloatArray
from vista_rt.perception.pointcloud import backproject
from vista_rt.policy.base import ActionChunk, Observation
from vista_rt.policy.scripted import tcp_to_fingertip, trapezoid

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from vista_rt.config import Config

log = structlog.get_logger(__name__)


class Phase(enum.Enum):
    LOCATE = "locate"
    APPROACH = "approach"
    DESCEND = "descend"
    CLOSE = "close"
    SQUEEZE = "squeeze"
    TWIST = "twist"
    RELEASE = "release"
    RETURN = "return"
    LIFT = "lift"
    HOLD = "hold"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class CapExpertParams:
    dt: float = 0.05
    n_steps: int = 8
    speed: float = 0.12  # m/s cruise
    accel: float = 0.6  # m/s^2
    # rad/s wrist cruise (the guard allows 1 rad/s). The guard limits each command's first
    # segment from the arm state read at the start of the tick, ~30 ms before the command:
    # with the first waypoint one tick ahead that caps the achieved speed at ~0.5 rad/s, with
    # it ``lookahead_steps`` ticks ahead at ~1 / (1 + 0.03 / (0.05 * lookahead_steps)).
    angular_speed: float = 0.8
    lookahead_steps: int = 3
    angular_accel: float = 3.0  # rad/s^2
    tip_offset: float = 0.0  # m from the TCP down to the fingertips (tool z)
    approach_clearance: float = 0.04  # m above the cap top
    grasp_depth: float = 0.015  # m the fingertips go below the cap top
    open_width: float = 0.08
    release_gap: float = 0.02  # m the fingers open beyond the grip opening to turn back
    close_increment: float = 0.002  # m per tick while far from anything
    approach_increment: float = 0.004  # m per tick while well above the last grip opening
    squeeze_increment: float = 0.0004
    relax_increment: float = 0.0004
    contact_threshold: float = 0.5
    grip_lo: float = 0.0012  # m, squeeze band (mean |dx| along both fingers)
    grip_hi: float = 0.0030
    center_gain: float = 0.5  # m of TCP shift per m of left/right squeeze imbalance
    center_step: float = 0.0003  # m per tick at most
    center_max: float = 0.006  # m total
    twist_angle: float = 2.0  # rad per grip (115 deg)
    thread_pitch: float = 0.003  # m per turn, nominal (standard bottle thread); the wrist rises with it
    shear_tip_samples: int = 4  # VDF samples nearest the tip that make up s_z
    shear_resist: float = 0.0007  # m: s_z above this = the thread resists
    shear_free_ratio: float = 0.3  # s_z below this fraction of the grip's peak, after resisting = cap free
    free_after: float = 0.35  # rad into a twist before "free" may be declared
    free_ticks: int = 2  # consecutive ticks of collapsed shear
    lag_gain: float = 1.5  # fingertip lag (rad) = lag_gain * s_z / r
    max_turns: float = 1.8  # estimated cap turns after which it lifts regardless
    max_grips: int = 10
    lift_height: float = 0.04
    hold_s: float = 0.5
    table_z: float = 0.0
    search_lo: tuple[float, float, float] = (-0.30, -0.55, 0.004)
    search_hi: tuple[float, float, float] = (0.30, -0.10, 0.30)
    max_close_width: float = 0.002  # nothing between the fingers below this opening


def yaw_rotvec(R0: FloatArray, yaw: float) -> FloatArray:
    """Rotation vector of ``Rz(yaw) @ R0``: the tool turned about the vertical by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out: FloatArray = matrix_to_rotvec(Rz @ R0)
    return out


def profile(a0: float, a1: float, v: float, a: float, dt: float) -> FloatArray:
    """Scalar trapezoidal profile from a0 to a1 sampled at dt (excluding a0, ending at a1)."""
    pts = trapezoid(np.array([a0, 0.0, 0.0]), np.array([a1, 0.0, 0.0]), v, a, dt)
    out: FloatArray = pts[:, 0].copy()
    return out


@dataclass(slots=True)
class Deformation:
    """The channels the expert watches, from one VDF ``(N, 4)`` = ``[dxL, dzL, dxR, dzR]``."""

    squeeze: float  # m, mean |dx| over both fingers and all samples
    imbalance: float  # m, mean |dxL| - mean |dxR|: > 0 when the left finger presses harder
    shear: float  # m, mean |dz| over both fingertips' last samples

    @staticmethod
    def of(vdf: np.ndarray, tip_samples: int) -> Deformation:
        v = np.asarray(vdf, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 4 or v.shape[0] < 1 or not np.all(np.isfinite(v)):
            return Deformation(0.0, 0.0, 0.0)
        k = max(1, min(tip_samples, v.shape[0]))
        left = float(np.mean(np.abs(v[:, 0])))
        right = float(np.mean(np.abs(v[:, 2])))
        shear = float(np.mean(np.abs(v[-k:, [1, 3]])))
        return Deformation(0.5 * (left + right), left - right, shear)


class CapExpert:
    name = "cap-expert"
    inline = True
    camera_roles = ("global",)  # it finds the object (or brush, or bottle) in the global depth

    def __init__(self, params: CapExpertParams) -> None:
        self.p = params
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.phase = Phase.LOCATE
        self._plan: FloatArray | None = None  # (k, 6) poses before the centring offset
        self._plan_t0 = 0.0
        self._phase_t0 = 0.0
        self._R0 = np.eye(3)
        self._target: FloatArray | None = None
        self._offset = np.zeros(3)  # centring shift of the TCP (base frame)
        self._yaw0 = 0.0  # wrist yaw at the start of every twist
        self._twist_yaw_end = 0.0
        self.grips = 0
        self.turned = 0.0  # estimated cap rotation (rad)
        self._grip_width = math.inf
        self._peak_shear = 0.0
        self._resisting = False
        self._ever_resisted = False
        self._low_shear_ticks = 0
        self.failure = ""
        self.free_detected = False

    # ------------------------------------------------------------------ perception helpers
    def _locate(self, obs: Observation) -> FloatArray | None:
        """``[x, y, z_top, size]`` of the highest thing on the table (the cap) from the global
        depth; ``size`` is the top face's extent (an upper bound for closing fast).

        A coarse pass (every 3rd pixel) finds the top; a full-resolution pass over the image
        window around it measures the top face (a few ms: this runs on the event loop).
        """
        view = obs.cameras.get("global")
        if view is None:
            return None
        depth = view.frame.depth
        lo = np.array(self.p.search_lo, dtype=np.float64)
        lo[2] = self.p.table_z + self.p.search_lo[2]
        hi = np.array(self.p.search_hi, dtype=np.float64)
        tips_z = obs.arm[-1].tcp_pose[2] - self.p.tip_offset
        hi[2] = min(hi[2], tips_z - 0.015)  # the gripper itself is in view
        stride = 3
        coarse = _backproject_window(depth, view.K, view.T_parent_cam, 0, 0, depth.shape[1], depth.shape[0], stride)
        pts, uv = coarse
        keep = np.all((pts >= lo) & (pts <= hi), axis=1)
        pts, uv = pts[keep], uv[keep]
        if pts.shape[0] < 10:
            return None
        top = float(np.max(pts[:, 2]))
        near_top = uv[pts[:, 2] > top - 0.006]
        pad = 2 * stride
        u0, v0 = (int(v) for v in np.maximum(near_top.min(axis=0) - pad, 0))
        u1 = int(min(near_top[:, 0].max() + pad + 1, depth.shape[1]))
        v1 = int(min(near_top[:, 1].max() + pad + 1, depth.shape[0]))
        fine, _ = _backproject_window(depth, view.K, view.T_parent_cam, u0, v0, u1, v1, 1)
        fine = fine[np.all((fine >= lo) & (fine <= hi), axis=1)]
        if fine.shape[0] < 10:
            return None
        top = float(np.percentile(fine[:, 2], 99.5))
        disc = fine[fine[:, 2] > top - 0.002]  # the cap's top face
        if disc.shape[0] < 3:
            return None
        # the face's extent, not its point median: seen obliquely, the near half of the face
        # covers more pixels than the far half
        lo_xy = np.percentile(disc[:, :2], 2, axis=0)
        hi_xy = np.percentile(disc[:, :2], 98, axis=0)
        cx, cy = 0.5 * (lo_xy + hi_xy)
        return np.array([float(cx), float(cy), top, float(np.max(hi_xy - lo_xy))])

    def _yaw_of(self, obs: Observation) -> float:
        """Measured wrist yaw about the vertical, relative to the orientation at LOCATE."""
        R = rotvec_to_matrix(obs.arm[-1].tcp_pose[3:]) @ self._R0.T
        return math.atan2(float(R[1, 0]), float(R[0, 0]))

    # ------------------------------------------------------------------ motion helpers
    def _move(self, obs: Observation, goal: FloatArray, yaw: float, phase: Phase) -> None:
        """Straight line from the current plan end (or measured pose) to ``goal`` at ``yaw``."""
        start = self._plan[-1, :3].copy() if self._plan is not None else obs.arm[-1].tcp_pose[:3] - self._offset
        pos = trapezoid(start, goal, self.p.speed, self.p.accel, self.p.dt)
        rot = np.repeat(yaw_rotvec(self._R0, yaw).reshape(1, 3), pos.shape[0], axis=0)
        self._plan = np.concatenate([pos, rot], axis=1)
        self._plan_t0 = obs.t + self.p.lookahead_steps * self.p.dt
        self._enter(phase, obs.t)

    def _turn(self, obs: Observation, yaw_to: float, rise: float, phase: Phase) -> None:
        """Turn the wrist about the tool axis from the plan's yaw to ``yaw_to`` while rising by
        ``rise`` (proportionally to the angle); x and y held."""
        p = self.p
        if self._plan is None:
            self._plan = np.concatenate([obs.arm[-1].tcp_pose[:3] - self._offset, obs.arm[-1].tcp_pose[3:]])[None]
        end = self._plan[-1]
        R = rotvec_to_matrix(end[3:]) @ self._R0.T
        yaw_from = math.atan2(float(R[1, 0]), float(R[0, 0]))
        yaws = profile(yaw_from, yaw_to, p.angular_speed, p.angular_accel, p.dt)
        span = yaw_to - yaw_from
        frac = (yaws - yaw_from) / span if abs(span) > 1e-9 else np.ones_like(yaws)
        plan = np.empty((yaws.shape[0], 6))
        plan[:, 0] = end[0]
        plan[:, 1] = end[1]
        plan[:, 2] = end[2] + frac * rise
        for i, yaw in enumerate(yaws):
            plan[i, 3:] = yaw_rotvec(self._R0, float(yaw))
        self._plan = plan
        self._plan_t0 = obs.t + p.lookahead_steps * p.dt
        self._enter(phase, obs.t)

    def _enter(self, phase: Phase, t: float) -> None:
        if phase != self.phase:
            log.debug(
                "cap_expert.phase",
                phase=phase.value,
                t=round(t, 3),
                grips=self.grips,
                turned_deg=round(math.degrees(self.turned)),
            )
        self.phase = phase
        self._phase_t0 = t

    def _plan_done(self, obs: Observation, tol: float = 0.004, ang_tol: float = 0.05) -> bool:
        """The plan's time is over and the measured pose has reached its end."""
        if self._plan is None:
            return True
        if obs.t < self._plan_t0 + self.p.dt * (self._plan.shape[0] - 1):
            return False
        end = self._plan[-1]
        cur = obs.arm[-1].tcp_pose
        if float(np.linalg.norm(cur[:3] - (end[:3] + self._offset))) > tol:
            return False
        R_err = rotvec_to_matrix(cur[3:]).T @ rotvec_to_matrix(end[3:])
        ang = math.acos(max(-1.0, min(1.0, (float(np.trace(R_err)) - 1.0) / 2.0)))
        return ang < ang_tol

    def _chunk(self, obs: Observation, gripper_delta: float, *, done: bool = False) -> ActionChunk:
        p = self.p
        k = p.n_steps
        t0 = obs.t + p.lookahead_steps * p.dt
        if self._plan is None:
            poses = np.repeat(obs.arm[-1].tcp_pose.reshape(1, 6), k, axis=0)
        else:
            idx = np.floor((t0 + p.dt * np.arange(k) - self._plan_t0) / p.dt + 0.5).astype(int)
            idx = np.clip(idx, 0, self._plan.shape[0] - 1)
            poses = self._plan[idx].copy()
            poses[:, :3] += self._offset
        deltas = np.zeros(k)
        deltas[0] = gripper_delta
        return ActionChunk(t0=t0, dt=p.dt, arm_poses=poses, gripper_deltas=deltas, done=done, label=self.phase.value)

    # ------------------------------------------------------------------ grip regulation
    def _grip_correction(self, d: Deformation) -> float:
        """Relative gripper increment that keeps the squeeze inside the band."""
        p = self.p
        if d.squeeze < p.grip_lo:
            return -p.squeeze_increment
        if d.squeeze > p.grip_hi:
            return p.relax_increment
        return 0.0

    def _centre(self, obs: Observation, d: Deformation) -> None:
        """Shift the TCP along the closing axis toward the finger that presses less: an
        off-centre grip pushes the free-standing bottle sideways while the wrist turns."""
        p = self.p
        x_axis = rotvec_to_matrix(obs.arm[-1].tcp_pose[3:])[:, 0]  # tool x = closing axis, left -> right
        step = float(np.clip(-p.center_gain * d.imbalance, -p.center_step, p.center_step))
        off = self._offset + step * np.array([x_axis[0], x_axis[1], 0.0])
        n = float(np.linalg.norm(off))
        self._offset = off if n <= p.center_max else off * (p.center_max / n)

    # ------------------------------------------------------------------ policy
    def predict(self, obs: Observation) -> ActionChunk:
        p = self.p
        c = float(obs.c_window[-1]) if obs.c_window.size else 0.0
        vdf = obs.perception[-1].vdf if obs.perception else np.zeros((0, 4))
        d = Deformation.of(vdf, p.shear_tip_samples)
        width = obs.gripper[-1].width
        ph = self.phase

        if ph == Phase.LOCATE:
            self._R0 = rotvec_to_matrix(obs.arm[-1].tcp_pose[3:])
            target = self._locate(obs)
            if target is None:
                return self._chunk(obs, 0.0)
            self._target = target[:3]
            self._grip_width = float(target[3])  # seen size: close fast down to it
            log.info(
                "cap_expert.located",
                x=round(float(target[0]), 4),
                y=round(float(target[1]), 4),
                top=round(float(target[2]), 4),
                size=round(float(target[3]), 4),
            )
            above = np.array([target[0], target[1], target[2] + p.approach_clearance + p.tip_offset])
            self._move(obs, above, self._yaw0, Phase.APPROACH)
            return self._chunk(obs, p.open_width - width)
        tgt = self._target
        if tgt is None:
            self._enter(Phase.FAILED, obs.t)
            return self._chunk(obs, 0.0, done=True)

        if ph == Phase.APPROACH:
            if self._plan_done(obs):
                grip_z = tgt[2] - p.grasp_depth + p.tip_offset
                self._move(obs, np.array([tgt[0], tgt[1], grip_z]), self._yaw0, Phase.DESCEND)
            return self._chunk(obs, p.open_width - width)

        if ph == Phase.DESCEND:
            if self._plan_done(obs):
                self._enter(Phase.CLOSE, obs.t)
            return self._chunk(obs, 0.0)

        if ph == Phase.CLOSE:
            if c > p.contact_threshold:
                self._enter(Phase.SQUEEZE, obs.t)
                return self._chunk(obs, 0.0)
            if width <= p.max_close_width:
                self.failure = f"closed to {width * 100:.1f} cm without touching the cap"
                log.warning("cap_expert.failed", reason=self.failure)
                self._enter(Phase.FAILED, obs.t)
                return self._chunk(obs, 0.0, done=True)
            fast = width > self._grip_width + 0.006
            return self._chunk(obs, -(p.approach_increment if fast else p.close_increment))

        if ph == Phase.SQUEEZE:
            self._centre(obs, d)
            if c < 0.5 * p.contact_threshold:  # lost the contact (the cap moved away): close again
                self._enter(Phase.CLOSE, obs.t)
                return self._chunk(obs, -p.close_increment)
            if d.squeeze >= p.grip_lo:
                self._grip_width = width
                self._start_twist(obs)
                return self._chunk(obs, 0.0)
            return self._chunk(obs, -p.squeeze_increment)

        if ph == Phase.TWIST:
            return self._twist_tick(obs, d, c, width)

        if ph == Phase.RELEASE:
            goal = self._grip_width + p.release_gap
            if width >= goal - 0.012 or obs.t - self._phase_t0 > 1.0:
                self._turn(obs, self._yaw0, 0.0, Phase.RETURN)
            return self._chunk(obs, max(0.0, goal - width))

        if ph == Phase.RETURN:
            if self._plan_done(obs):
                self._enter(Phase.CLOSE, obs.t)
            return self._chunk(obs, max(0.0, self._grip_width + p.release_gap - width))

        if ph == Phase.LIFT:
            if self._plan_done(obs):
                self._enter(Phase.HOLD, obs.t)
            return self._chunk(obs, p.relax_increment if d.squeeze > p.grip_hi else 0.0)

        if ph == Phase.HOLD:
            done = obs.t - self._phase_t0 >= p.hold_s
            if done:
                self._enter(Phase.DONE, obs.t)
            return self._chunk(obs, 0.0, done=done)

        return self._chunk(obs, 0.0, done=True)

    def _start_twist(self, obs: Observation) -> None:
        p = self.p
        self._twist_yaw_end = self._yaw0 + p.twist_angle
        self._peak_shear = 0.0
        self._resisting = False
        self._low_shear_ticks = 0
        self.grips += 1
        rise = p.thread_pitch / (2 * math.pi) * p.twist_angle
        self._turn(obs, self._twist_yaw_end, rise, Phase.TWIST)

    def _twist_tick(self, obs: Observation, d: Deformation, c: float, width: float) -> ActionChunk:
        p = self.p
        self._centre(obs, d)
        self._peak_shear = max(self._peak_shear, d.shear)
        if d.shear > p.shear_resist:
            self._resisting = self._ever_resisted = True
        into = _wrap(self._yaw_of(obs) - self._yaw0)
        gripping = c > p.contact_threshold and d.squeeze > 0.5 * p.grip_lo
        turning = p.free_after < into < p.twist_angle - 0.2
        collapsed = d.shear < p.shear_free_ratio * self._peak_shear
        # the shear collapsed after resisting in this twist, or this twist turns a cap that
        # resisted before without any resistance at all (it came off at the end of the last one)
        never = not self._resisting and self._ever_resisted and into > 2 * p.free_after
        freeing = gripping and turning and ((self._resisting and collapsed) or never)
        self._low_shear_ticks = self._low_shear_ticks + 1 if freeing else 0
        if self._low_shear_ticks >= p.free_ticks:
            # the fingertips stopped bending while the wrist turns the held cap: off the thread
            self.turned += into
            self.free_detected = True
            log.info("cap_expert.free", grips=self.grips, turned_deg=round(math.degrees(self.turned)))
            self._lift(obs)
            return self._chunk(obs, 0.0)
        if self._plan_done(obs):
            radius = max(0.5 * width, 0.005)
            lag = min(p.lag_gain * d.shear / radius, p.twist_angle)
            self.turned += max(0.0, into - lag)
            log.info(
                "cap_expert.twisted",
                grips=self.grips,
                lag_deg=round(math.degrees(lag)),
                turned_deg=round(math.degrees(self.turned)),
                shear_mm=round(d.shear * 1000, 2),
            )
            if self.turned >= 2 * math.pi * p.max_turns or self.grips >= p.max_grips:
                self._lift(obs)
                return self._chunk(obs, 0.0)
            self._enter(Phase.RELEASE, obs.t)
            return self._chunk(obs, self._grip_width + p.release_gap - width)
        return self._chunk(obs, self._grip_correction(d))

    def _lift(self, obs: Observation) -> None:
        """Straight up from where the wrist is now, holding its yaw and the grip."""
        xy = self._plan[-1, :2] if self._plan is not None else obs.arm[-1].tcp_pose[:2] - self._offset[:2]
        z = float(obs.arm[-1].tcp_pose[2]) + self.p.lift_height
        self._plan = None  # start from the measured pose
        self._move(obs, np.array([xy[0], xy[1], z]), self._yaw_of(obs), Phase.LIFT)


def _backproject_window(
    depth: np.ndarray, K: FloatArray, T: FloatArray, u0: int, v0: int, u1: int, v1: int, stride: int
) -> tuple[FloatArray, np.ndarray]:
    """Points (parent frame) and their pixel coordinates (u, v) of an image window."""
    win = depth[v0:v1, u0:u1]
    Kw = K.copy()
    Kw[0, 2] -= u0
    Kw[1, 2] -= v0
    pts = backproject(win, Kw, T, stride=stride)
    d = win[::stride, ::stride]
    v, u = np.nonzero(d > 0)
    uv = np.stack([u * stride + u0, v * stride + v0], axis=1)
    return pts, uv


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def cap_expert_for(cfg: Config, hal: Hal) -> CapExpert:
    """The cap expert with its parameters taken from the service configuration."""
    tip = tcp_to_fingertip(cfg, hal)
    g = cfg.hal.gripper
    ws = cfg.safety.workspace
    return CapExpert(
        CapExpertParams(
            dt=cfg.runtime.period,
            n_steps=cfg.policy.n_action_steps,
            speed=min(0.12, cfg.safety.max_tcp_speed * 0.8),
            accel=min(0.6, cfg.safety.max_tcp_accel * 0.5),
            angular_speed=min(0.8, cfg.safety.max_tcp_angular_speed * 0.8),
            tip_offset=tip,
            open_width=g.width_max * 0.95,
            close_increment=cfg.policy.close_increment,
            contact_threshold=cfg.policy.contact_threshold,
            table_z=cfg.hal.sim.table_height,
            search_lo=(ws.min[0], ws.min[1], 0.004),
            search_hi=(ws.max[0], ws.max[1], ws.max[2]),
            max_close_width=g.width_min + 0.002,
        )
    )
