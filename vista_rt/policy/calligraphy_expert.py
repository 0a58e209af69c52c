"""Scripted calligraphy expert: take the brush, feel the paper, write with a steady press.

It uses only what the robot observes at run time: the global camera's depth (where the brush
hangs, how long it is, where and how high the paper is), the measured TCP pose and gripper
opening, the VDF (its dz channels), the deformation energy and c_t. It never reads the true
brush size, platform height or tip position.

The gripper holds the brush with the fingers level (pointing ``finger_yaw`` from base +x)
and the gripper-root z axis up, so the handle lies along the fingers' out-of-plane axis:
pressing the tip on the paper pushes the handle up and bends the fin-ray fingers out of
plane, which the VDF reports as z-deformation. The writing controller regulates that
z-deformation (:func:`z_deformation`, relative to its value with the tip in the air).

Phases:
  LOCATE   -> global depth: brush axis, top and tip; paper plane (height, centre)
  APPROACH -> beside the handle (-x), rotating the wrist, pre-closing to the seen width + margin
  ENGAGE   -> slide along +x so the open fingers straddle the handle ``grip_below_top`` under its top
  CLOSE    -> close by increments (``close_increment``; twice that while the opening is still
              clearly wider than the handle seen) until c_t > contact_threshold
  SQUEEZE  -> close by ``squeeze_increment`` until the energy reaches ``grip_energy``
  UNHOOK   -> lift the collar off the rack and pull the brush out of the slot (-x)
  CARRY    -> rise, cross to the stroke start, descend to ``hover_clearance`` over the paper
              (the tip height comes from the depth-measured tip, not from the true brush)
  HOVER    -> hold still; the mean z-deformation is the no-contact baseline s0
  PROBE    -> descend at ``probe_speed`` until s - s0 > ``contact_dz`` (the paper is felt)
  PRESS    -> regulate the TCP height until s - s0 settles at ``entry_fraction * press_dz``
  WRITE    -> move ``stroke_length`` along -x while the same loop keeps s - s0 at ``press_dz``
              (reached over ``entry_ramp_s``): a small PI loop on the z-deformation, which also
              follows a platform that moves and a paper lower than any seen in training
  LIFT     -> raise the brush off the paper and hold it; done
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import structlog
from scipy.spatial.transform import Rotation, Slerp

from hw.types import FloatArray
from vista_rt.perception.pointcloud import backproject, crop
from vista_rt.policy.base import ActionChunk, CameraView, Observation
from vista_rt.policy.scripted import trapezoid

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from vista_rt.config import Config

log = structlog.get_logger(__name__)


class Phase(enum.Enum):
    LOCATE = "locate"
    APPROACH = "approach"
    ENGAGE = "engage"
    CLOSE = "close"
    SQUEEZE = "squeeze"
    UNHOOK = "unhook"
    CARRY = "carry"
    HOVER = "hover"
    PROBE = "probe"
    PRESS = "press"
    WRITE = "write"
    LIFT = "lift"
    DONE = "done"
    FAILED = "failed"


def finger_direction(yaw: float) -> FloatArray:
    """Horizontal unit vector of the fingers, ``yaw`` radians from base +x toward +y."""
    out: FloatArray = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return out


def writing_orientation(yaw: float = 0.0) -> FloatArray:
    """Rotation vector of the TCP with the fingers horizontal along :func:`finger_direction`
    and the gripper-root z axis up: tool z = fingers, tool y = -z (the TCP y axis is minus the
    gripper-root z axis)."""
    z = finger_direction(yaw)
    y = np.array([0.0, 0.0, -1.0])
    out: FloatArray = Rotation.from_matrix(np.column_stack([np.cross(y, z), y, z])).as_rotvec()
    return out


def z_deformation(vdf: np.ndarray) -> float:
    """Mean out-of-plane deformation (m) of the outer half of both fingers: the VDF's dz
    channels (columns 1 and 3), where the bending under a load on the handle is largest."""
    arr = np.asarray(vdf, dtype=np.float64)
    n = arr.shape[0]
    return float(np.mean(arr[n // 2 :, [1, 3]]))


@dataclass(frozen=True, slots=True)
class CalligraphyParams:
    dt: float = 0.05
    n_steps: int = 8
    locate_timeout_s: float = 2.0
    # m/s peak of transfer moves: the guard's speed limit is checked against the measured pose of
    # the tick's start, so faster plans are clamped and lag behind (about half the guard's limit)
    speed: float = 0.13
    accel: float = 0.8  # m/s^2 peak of transfer moves
    # rad/s peak of the wrist rotation: the guard bounds each step against the measured pose,
    # which lags the command, so about half its 1 rad/s limit is what the arm really follows
    angular_speed: float = 0.5
    angular_accel: float = 3.0  # rad/s^2
    # fingers 20 deg from +x toward +y: 109 deg of wrist rotation from home instead of 120 at 0
    # deg, and every pose of the task stays within the UR3's reach
    finger_yaw: float = math.radians(20.0)
    insert: float = 0.03  # m from the fingertips to the handle axis along the fingers
    grip_below_top: float = 0.016  # m under the handle's top
    approach_back: float = 0.04  # m back along the fingers from the grasp pose: the rotation ends there
    preclose_margin: float = 0.005  # m each side beyond the seen handle width
    close_increment: float = 0.002
    squeeze_increment: float = 0.0012
    contact_threshold: float = 0.5
    grip_energy: float = 0.0023  # m, E_spatial to squeeze to
    min_width: float = 0.0015  # m, no squeezing below this opening
    closed_width: float = 0.0005  # m, fully closed: nothing between the fingers
    squeeze_timeout_s: float = 0.5
    unhook_lift: float = 0.012  # m, collar off the rack
    unhook_back: float = 0.035  # m along -x, out of the slot
    carry_clearance: float = 0.03  # m, tip above the paper while crossing
    hover_clearance: float = 0.012  # m, tip above the paper before probing
    hover_s: float = 0.15
    probe_speed: float = 0.025  # m/s
    probe_travel: float = 0.04  # m below the hover height before giving up
    contact_dz: float = 0.0002  # m of z-deformation rise that means contact
    press_dz: float = 0.001  # m of z-deformation held while writing
    # the stroke's entry is pressed lighter: without the drag of the moving tip the same
    # z-deformation means a deeper press (a blot); the target ramps up as the stroke starts
    entry_fraction: float = 0.7
    entry_ramp_s: float = 0.3
    ki: float = 2.2  # m of height per m of z-deformation error, per tick
    kp: float = 2.5  # m of height per m of z-deformation error change, per tick
    max_step: float = 0.002  # m height change per tick
    settle_ticks: int = 3
    press_timeout_s: float = 1.2
    write_speed: float = 0.09  # m/s
    write_accel: float = 0.4  # m/s^2
    stroke_length: float = 0.09  # m
    lift_height: float = 0.015
    table_z: float = 0.0
    search_lo: tuple[float, float] = (-0.30, -0.55)
    search_hi: tuple[float, float] = (0.30, -0.10)


@dataclass(slots=True)
class SceneEstimate:
    """What LOCATE saw (base frame, metres)."""

    handle_xy: FloatArray
    handle_top: float
    tip_z: float
    handle_width: float
    paper_z: float
    paper_center: FloatArray
    paper_half: FloatArray = field(default_factory=lambda: np.zeros(2))


def _plan(
    p0: FloatArray, p1: FloatArray, r0: Rotation, r1: Rotation, p: CalligraphyParams, speed: float | None = None
) -> FloatArray:
    """(k, 6) poses from p0/r0 to p1/r1 sampled at dt, excluding the start: one trapezoidal
    speed profile along the straight line and the slerp, within the linear and angular
    speed and acceleration limits."""
    v = p.speed if speed is None else speed
    dist = float(np.linalg.norm(p1 - p0))
    angle = float((r1 * r0.inv()).magnitude())
    if dist < 1e-6 and angle < 1e-6:
        out0: FloatArray = np.concatenate([p1, r1.as_rotvec()]).reshape(1, 6)
        return out0
    v_s = min(v / max(dist, 1e-9), p.angular_speed / max(angle, 1e-9))
    a_s = min(p.accel / max(dist, 1e-9), p.angular_accel / max(angle, 1e-9))
    s = trapezoid(np.zeros(3), np.array([1.0, 0.0, 0.0]), v_s, a_s, p.dt)[:, 0]
    pos = p0 + np.outer(s, p1 - p0)
    rots = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))(np.clip(s, 0.0, 1.0)).as_rotvec()
    out: FloatArray = np.concatenate([pos, rots], axis=1)
    return out


class CalligraphyExpert:
    name = "calligraphy-expert"
    inline = True
    camera_roles = ("global",)  # it finds the object (or brush, or bottle) in the global depth

    def __init__(self, params: CalligraphyParams) -> None:
        self.p = params
        self._rot = Rotation.from_rotvec(writing_orientation(params.finger_yaw))
        self._h = finger_direction(params.finger_yaw)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.phase = Phase.LOCATE
        self.failure = ""
        self.est: SceneEstimate | None = None
        self._locate_t0: float | None = None
        self._plan: FloatArray | None = None
        self._plan_t0 = 0.0
        self._phase_t0 = 0.0
        self._tip_offset = 0.0
        self._s0 = 0.0
        self._s_samples: list[float] = []
        self._z_cmd = 0.0
        self._e_prev = 0.0
        self._settled = 0
        self._write_x: FloatArray = np.zeros(1)
        self._write_t0 = 0.0
        self._write_k = 0
        self._hold: FloatArray | None = None
        # (t, phase, commanded height, z-deformation s - s0, energy, c_t, width) per tick
        self.trace: list[tuple[float, str, float, float, float, float, float]] = []

    # ------------------------------------------------------------------ perception helpers
    def locate(self, obs: Observation) -> SceneEstimate | None:
        """Brush and paper from the global depth image (None when they are not both seen)."""
        view = obs.cameras.get("global")
        if view is None:
            return None
        p = self.p
        pts = backproject(view.frame.depth, view.K, view.T_parent_cam, stride=2)
        top_z = obs.arm[-1].tcp_pose[2] - 0.01  # the gripper itself is in view: stay below it
        pts = crop(pts, (p.search_lo[0], p.search_lo[1], p.table_z + 0.004), (p.search_hi[0], p.search_hi[1], top_z))
        if pts.shape[0] < 100:
            return None
        # the paper: the largest horizontal surface above the table
        z = pts[:, 2]
        bins = np.arange(p.table_z + 0.004, float(z.max()) + 0.002, 0.002)
        if bins.shape[0] < 2:
            return None
        hist, edges = np.histogram(z, bins=bins)
        mode = 0.5 * (edges[int(np.argmax(hist))] + edges[int(np.argmax(hist)) + 1])
        plane = pts[np.abs(z - mode) < 0.003]
        paper_z = float(np.median(plane[:, 2]))
        plane = plane[np.abs(plane[:, 2] - paper_z) < 0.0015]
        lo = np.percentile(plane[:, :2], 1, axis=0)
        hi = np.percentile(plane[:, :2], 99, axis=0)
        # the brush: the highest thing outside the platform's footprint (coarse), ...
        margin = 0.01
        rest = pts[np.any((pts[:, :2] < lo - margin) | (pts[:, :2] > hi + margin), axis=1)]
        if rest.shape[0] < 5:
            return None
        coarse_top = float(rest[:, 2].max())
        coarse_xy = np.median(rest[rest[:, 2] > coarse_top - 0.01, :2], axis=0)
        # ... then its column at full resolution: top, axis, width and bristle tip
        column = self._column_points(view, coarse_xy, coarse_top, radius=0.012)
        if column.shape[0] < 5:
            return None
        handle_top = float(column[:, 2].max())
        upper = column[column[:, 2] > handle_top - 0.025]  # the handle above its collar
        width = float(np.percentile(upper[:, 0], 95) - np.percentile(upper[:, 0], 5)) + 0.001
        width = min(max(width, 0.004), 0.02)
        xy = np.median(upper[:, :2], axis=0)
        # the visible points lie on the near half of the handle: shift the centre away from the camera
        away = xy - view.T_parent_cam[:2, 3]
        away /= max(float(np.linalg.norm(away)), 1e-9)
        xy = xy + 0.7 * (width / 2) * away
        axis = column[np.linalg.norm(column[:, :2] - xy, axis=1) < 0.006]
        if axis.shape[0] < 3:
            return None
        return SceneEstimate(
            handle_xy=xy,
            handle_top=handle_top,
            tip_z=float(axis[:, 2].min()),
            handle_width=width,
            paper_z=paper_z,
            paper_center=0.5 * (lo + hi),
            paper_half=0.5 * (hi - lo),
        )

    def _column_points(self, view: CameraView, xy: FloatArray, top: float, radius: float) -> FloatArray:
        """Depth points within ``radius`` of the vertical line through ``xy`` (above the table
        and the rack's foot), back-projecting at full resolution only the image window around
        that line."""
        p = self.p
        none: FloatArray = np.zeros((0, 3))
        T_cam_base = np.linalg.inv(view.T_parent_cam)
        ends = np.array([[xy[0], xy[1], p.table_z], [xy[0], xy[1], top + 0.01]])
        cam = ends @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
        if np.any(cam[:, 2] <= 0):
            return none
        uv = (cam[:, :2] / cam[:, 2:3]) @ view.K[:2, :2].T + view.K[:2, 2]
        depth = view.frame.depth
        h, w = depth.shape
        pad = 10
        u0, u1 = int(max(0, uv[:, 0].min() - pad)), int(min(w, uv[:, 0].max() + pad + 1))
        v0, v1 = int(max(0, uv[:, 1].min() - pad)), int(min(h, uv[:, 1].max() + pad + 1))
        if u1 <= u0 or v1 <= v0:
            return none
        win = np.zeros_like(depth)
        win[v0:v1, u0:u1] = depth[v0:v1, u0:u1]
        pts = backproject(win, view.K, view.T_parent_cam, stride=1)
        keep = (np.linalg.norm(pts[:, :2] - xy, axis=1) < radius) & (pts[:, 2] > p.table_z + 0.009)
        out: FloatArray = pts[keep]
        return out

    # ------------------------------------------------------------------ plan helpers
    def _enter(self, phase: Phase, t: float) -> None:
        if phase != self.phase:
            log.info("calligraphy_expert.phase", phase=phase.value, t=round(t, 3))
        self.phase = phase
        self._phase_t0 = t

    def _move(self, obs: Observation, goals: list[FloatArray], phase: Phase, speed: float | None = None) -> None:
        cur = obs.arm[-1].tcp_pose
        start = self._hold[:3] if self._hold is not None else cur[:3]
        r = Rotation.from_rotvec(self._hold[3:] if self._hold is not None else cur[3:])
        segs = []
        for g in goals:
            seg = _plan(start, g, r, self._rot, self.p, speed)
            segs.append(seg)
            start, r = g, self._rot
        self._plan = np.concatenate(segs, axis=0)
        self._plan_t0 = obs.t + self.p.dt
        self._hold = self._plan[-1].copy()
        self._enter(phase, obs.t)

    def _plan_done(self, obs: Observation, tol: float = 0.003, rot_tol: float = 0.025) -> bool:
        """The plan's time is over and the measured pose is within ``tol`` (m) and ``rot_tol`` (rad)."""
        if self._plan is None:
            return True
        end_t = self._plan_t0 + self.p.dt * (self._plan.shape[0] - 1)
        if obs.t < end_t - 1e-9:
            return False
        pose = obs.arm[-1].tcp_pose
        end = self._plan[-1]
        if float(np.linalg.norm(pose[:3] - end[:3])) >= tol:
            return False
        err = Rotation.from_rotvec(pose[3:]) * Rotation.from_rotvec(end[3:]).inv()
        return float(err.magnitude()) < rot_tol

    def _chunk(self, obs: Observation, gripper_delta: float = 0.0, *, done: bool = False) -> ActionChunk:
        p = self.p
        t0 = obs.t + p.dt
        if self._plan is None:
            hold = self._hold if self._hold is not None else obs.arm[-1].tcp_pose.copy()
            poses = np.repeat(hold.reshape(1, 6), p.n_steps, axis=0)
        else:
            idx = np.floor((t0 + p.dt * np.arange(p.n_steps) - self._plan_t0) / p.dt + 0.5).astype(int)
            poses = self._plan[np.clip(idx, 0, self._plan.shape[0] - 1)]
        deltas = np.zeros(p.n_steps)
        deltas[0] = gripper_delta
        return ActionChunk(t0=t0, dt=p.dt, arm_poses=poses, gripper_deltas=deltas, done=done, label=self.phase.value)

    def _regulated_chunk(self, obs: Observation, x_of: np.ndarray) -> ActionChunk:
        """Poses at x positions ``x_of`` (n_steps,) with the regulated height."""
        p = self.p
        if self._hold is None:
            raise ValueError("calligraphy expert: no hold pose while regulating")
        poses = np.repeat(self._hold.reshape(1, 6), p.n_steps, axis=0)
        poses[:, 0] = x_of
        poses[:, 2] = self._z_cmd
        self._hold = poses[0].copy()
        self._plan = None
        return ActionChunk(
            t0=obs.t + p.dt, dt=p.dt, arm_poses=poses, gripper_deltas=np.zeros(p.n_steps), label=self.phase.value
        )

    def _regulate(self, s_rel: float, target: float) -> float:
        """One PI step on the TCP height toward ``target``; returns the error (m of z-deformation)."""
        p = self.p
        e = s_rel - target
        step = p.ki * e + p.kp * (e - self._e_prev)
        self._e_prev = e
        self._z_cmd += float(np.clip(step, -p.max_step, p.max_step))
        return e

    def _fail(self, obs: Observation, why: str) -> ActionChunk:
        self.failure = why
        log.warning("calligraphy_expert.failed", reason=why, phase=self.phase.value)
        self._enter(Phase.FAILED, obs.t)
        self._plan = None
        return self._chunk(obs, done=True)

    # ------------------------------------------------------------------ policy
    def predict(self, obs: Observation) -> ActionChunk:
        p = self.p
        c = float(obs.c_window[-1]) if obs.c_window.size else 0.0
        per = obs.perception[-1] if obs.perception else None
        energy = per.energy if per is not None else 0.0
        s = z_deformation(per.vdf) if per is not None and per.valid else self._s0
        width = obs.gripper[-1].width
        tcp = obs.arm[-1].tcp_pose
        t = obs.t
        self.trace.append((t, self.phase.value, self._z_cmd, s - self._s0, energy, c, width))

        if self.phase == Phase.LOCATE:
            est = self.locate(obs)
            if est is None:
                if self._locate_t0 is None:
                    self._locate_t0 = t
                elif t - self._locate_t0 > p.locate_timeout_s:
                    return self._fail(obs, "brush or paper not found in the global depth image")
                return self._chunk(obs)
            self.est = est
            log.info(
                "calligraphy_expert.located",
                handle=np.round(est.handle_xy, 4).tolist(),
                top=round(est.handle_top, 4),
                tip=round(est.tip_z, 4),
                width=round(est.handle_width, 4),
                paper_z=round(est.paper_z, 4),
                paper_center=np.round(est.paper_center, 4).tolist(),
            )
            # the wrist turns on the way to a pose beside the handle (fingers clear of it), ...
            grip_z = est.handle_top - p.grip_below_top
            beside = self._tcp_for_brush(est.handle_xy, grip_z) - p.approach_back * self._h
            self._move(obs, [beside], Phase.APPROACH)
            return self._chunk(obs, self._preclose_delta(width))
        est = self.est
        if est is None:
            return self._fail(obs, "no scene estimate")

        if self.phase == Phase.APPROACH:
            if self._plan_done(obs):
                # ... then the open fingers slide along their length around the handle
                grip_z = est.handle_top - p.grip_below_top
                goal = self._tcp_for_brush(est.handle_xy, grip_z)
                self._move(obs, [goal], Phase.ENGAGE, speed=0.1)
            return self._chunk(obs, self._preclose_delta(width))
        if self.phase == Phase.ENGAGE:
            if self._plan_done(obs):
                self._enter(Phase.CLOSE, t)
            return self._chunk(obs, self._preclose_delta(width))
        if self.phase == Phase.CLOSE:
            if c > p.contact_threshold:
                self._enter(Phase.SQUEEZE, t)
                return self._chunk(obs)
            if width <= p.closed_width:
                return self._fail(obs, f"closed to {width * 1000:.1f} mm without feeling the handle")
            # fast while clearly wider than the handle seen, then by close_increment
            gap = width - (est.handle_width + 0.004)
            return self._chunk(obs, -min(max(p.close_increment, gap), 2 * p.close_increment))
        if self.phase == Phase.SQUEEZE:
            if energy >= p.grip_energy or width <= p.min_width or t - self._phase_t0 > p.squeeze_timeout_s:
                self._tip_offset = float(tcp[2]) - est.tip_z
                up = tcp[:3] + np.array([0.0, 0.0, p.unhook_lift])
                self._hold = None
                self._move(obs, [up], Phase.UNHOOK, speed=0.1)
                return self._chunk(obs)
            return self._chunk(obs, -p.squeeze_increment)
        if self.phase == Phase.UNHOOK:
            if self._plan_done(obs):
                # the stroke runs along -x, starting at the end nearer the rack
                start = est.paper_center + np.array([p.stroke_length / 2, 0.0])
                z_carry = max(float(tcp[2]), est.paper_z + self._tip_offset + p.carry_clearance)
                z_hover = est.paper_z + self._tip_offset + p.hover_clearance
                # out of the rack's slot (-x) and up, then one straight line down to the hover
                # pose: the tip stays >= 60 % of carry_clearance above the paper at its edge
                goals = [
                    np.array([tcp[0] - p.unhook_back, tcp[1], z_carry]),
                    self._tcp_for_brush(start, z_hover),
                ]
                self._move(obs, goals, Phase.CARRY)
            return self._chunk(obs)
        if self.phase == Phase.CARRY:
            if self._plan_done(obs):
                self._s_samples = []
                self._enter(Phase.HOVER, t)
            return self._chunk(obs)
        if self.phase == Phase.HOVER:
            self._s_samples.append(s)
            if t - self._phase_t0 >= p.hover_s and len(self._s_samples) >= 3:
                self._s0 = float(np.median(self._s_samples[-4:]))
                self._z_cmd = float(self._hold[2]) if self._hold is not None else float(tcp[2])
                self._plan = None
                self._enter(Phase.PROBE, t)
            return self._chunk(obs)
        s_rel = s - self._s0
        if self.phase == Phase.PROBE:
            if s_rel > p.contact_dz:
                log.info("calligraphy_expert.contact", z=round(float(tcp[2]), 4), s_rel=round(s_rel, 5))
                self._e_prev = s_rel - p.entry_fraction * p.press_dz
                self._settled = 0
                self._enter(Phase.PRESS, t)
            else:
                self._z_cmd -= p.probe_speed * p.dt
                hover_z = est.paper_z + self._tip_offset + p.hover_clearance
                if self._z_cmd < hover_z - p.probe_travel:
                    return self._fail(obs, "descended past the expected paper height without feeling contact")
            hold = self._hold if self._hold is not None else tcp
            return self._regulated_chunk(obs, np.full(p.n_steps, float(hold[0])))
        hold_x = float(self._hold[0]) if self._hold is not None else float(tcp[0])
        entry = p.entry_fraction * p.press_dz
        if self.phase == Phase.PRESS:
            e = self._regulate(s_rel, entry)
            self._settled = self._settled + 1 if abs(e) < 0.25 * entry else 0
            if self._settled >= p.settle_ticks or t - self._phase_t0 > p.press_timeout_s:
                self._write_x = hold_x - p.stroke_length * self._write_profile()
                self._write_t0 = t + p.dt
                self._enter(Phase.WRITE, t)
            return self._regulated_chunk(obs, np.full(p.n_steps, hold_x))
        if self.phase == Phase.WRITE:
            ramp = min(1.0, max(0.0, (t - self._write_t0) / p.entry_ramp_s))
            self._regulate(s_rel, entry + ramp * (p.press_dz - entry))
            k = np.floor((obs.t + p.dt * (1 + np.arange(p.n_steps)) - self._write_t0) / p.dt + 0.5).astype(int)
            xs = self._write_x[np.clip(k, 0, self._write_x.shape[0] - 1)]
            chunk = self._regulated_chunk(obs, xs)
            if k[0] >= self._write_x.shape[0] - 1:
                self._hold = chunk.arm_poses[-1].copy()
                up = self._hold[:3] + np.array([0.0, 0.0, p.lift_height])
                self._move(obs, [up], Phase.LIFT, speed=0.15)
                return self._chunk(obs)
            return chunk
        if self.phase == Phase.LIFT:
            if self._plan_done(obs):
                self._enter(Phase.DONE, t)
                return self._chunk(obs, done=True)
            return self._chunk(obs)
        return self._chunk(obs, done=True)

    # ------------------------------------------------------------------ small helpers
    def _tcp_for_brush(self, brush_xy: FloatArray, z: float) -> FloatArray:
        """TCP position that holds the handle axis at ``brush_xy``, ``insert`` inside the fingertips."""
        out: FloatArray = np.array([brush_xy[0], brush_xy[1], z]) + self.p.insert * self._h
        return out

    def _preclose_delta(self, width: float) -> float:
        est = self.est
        target = 0.035 if est is None else min(max(est.handle_width + 2 * self.p.preclose_margin, 0.016), 0.04)
        return target - width

    def _write_profile(self) -> FloatArray:
        """Fraction of the stroke done at each tick of the writing motion (trapezoidal speed)."""
        p = self.p
        L = p.stroke_length
        s = trapezoid(np.zeros(3), np.array([1.0, 0.0, 0.0]), p.write_speed / L, p.write_accel / L, p.dt)[:, 0]
        out: FloatArray = np.concatenate([[0.0], s])
        return out


def calligraphy_expert_for(cfg: Config, hal: Hal) -> CalligraphyExpert:
    """The expert with parameters from the service configuration and the task options."""
    from vista_rt.tasks.calligraphy import parse_options

    opts = parse_options(cfg.task.options)
    ws = cfg.safety.workspace
    return CalligraphyExpert(
        CalligraphyParams(
            dt=cfg.runtime.period,
            n_steps=cfg.policy.n_action_steps,
            speed=min(0.13, cfg.safety.max_tcp_speed * 0.52),
            accel=min(0.8, cfg.safety.max_tcp_accel * 0.5),
            angular_speed=min(0.5, cfg.safety.max_tcp_angular_speed * 0.5),
            close_increment=cfg.policy.close_increment,
            contact_threshold=cfg.policy.contact_threshold,
            stroke_length=opts.stroke_mm / 1000,
            table_z=cfg.hal.sim.table_height,
            search_lo=(ws.min[0], ws.min[1]),
            search_hi=(ws.max[0], ws.max[1]),
        )
    )
