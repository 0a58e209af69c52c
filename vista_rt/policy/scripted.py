"""Scripted grasp expert: locate, close by increments until contact, squeeze to an energy target,
test the grip, lift, transport, place, release, retreat; re-grasp when the object is lost.

It uses only what the robot observes at run time: the global camera's depth (to find the
object on the table and to see whether it rose with the gripper), the measured TCP pose,
TCP contact force and gripper opening, and the deformation energy ``E`` and contact
confidence ``c_t`` from perception. It never reads the object's true size, pose, mass or
identity, and it treats every object alike: gentle first, firmer only after a slip.

Gripper actions are relative increments onto the measured opening. The controller keeps the
absolute goal its last increment set (``measured + increment``) and regulates that goal with
the energy error, then sends the difference to the opening it measures now; the fingers'
compliance makes the energy follow the goal within a tick. Different objects therefore end at
different openings for the same energy (the point of the relative action space).

Phases:
  LOCATE    -> object top, centre and extent in the global point cloud
  APPROACH  -> above it, the gripper pre-shaped to the seen extent + a margin
  DESCEND   -> fingertips ``grasp_depth`` below the object top
  CLOSE     -> close by ``close_increment`` per tick until the energy shows the first touch
  SQUEEZE   -> regulate the goal until the energy settles at the target (``grip_energy``
               first: gentle enough for the tofu and the card)
  TEST_LIFT -> lift ``test_lift`` with the goal frozen; a slip shows as a falling energy, or
               as a base (global depth) that did not rise with the gripper
  REOPEN    -> after a slip: let go, back down, raise the target by ``slip_gain``, CLOSE again
  LIFT      -> up to ``lift_height`` above the grasp height; while carrying, the energy is left
               alone inside its band, an energy falling below the settled value is a slip in
               the air (the target is raised), one far above it is eased
  TRANSPORT -> to the place target (``place_offset`` from where the object was first found)
  LOWER     -> down to the grasp height (+ ``place_clearance``), the last ``final_approach``
               slowly; stops at touchdown (the object's weight leaves the fingers: the TCP's
               vertical contact force rises)
  RELEASE   -> open by increments until contact is gone
  RETREAT   -> up by ``retreat_height``; done
  RECOVER   -> (contact lost while carrying, c_t < ``lost_threshold``: a drop or a knock) open,
               rise to a safe height, LOCATE again and re-grasp (at most ``max_attempts``)
  HOLD      -> (``transport=False``, the foundation's grasp-and-lift) hold for ``hold_s``
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import structlog

from hw.types import FloatArray
from vista_rt.perception.pointcloud import backproject, crop
from vista_rt.policy.base import ActionChunk, CameraView, Observation

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from vista_rt.config import Config

log = structlog.get_logger(__name__)

DEFAULT_PLACE_OFFSET = (0.12, 0.0)  # the grasping task's default place target (m, x and y)


class Phase(enum.Enum):
    LOCATE = "locate"
    APPROACH = "approach"
    DESCEND = "descend"
    CLOSE = "close"
    SQUEEZE = "squeeze"
    TEST_LIFT = "test_lift"
    REOPEN = "reopen"
    LIFT = "lift"
    TRANSPORT = "transport"
    LOWER = "lower"
    RELEASE = "release"
    RETREAT = "retreat"
    RECOVER = "recover"
    HOLD = "hold"
    DONE = "done"
    FAILED = "failed"


# the phases whose step reads the global depth (a step that changes phase reads nothing more)
_READS_GLOBAL = frozenset({Phase.LOCATE, Phase.SQUEEZE, Phase.TEST_LIFT})


@dataclass(frozen=True, slots=True)
class GraspParams:
    dt: float = 0.05
    n_steps: int = 8
    speed: float = 0.2  # m/s cruise
    accel: float = 0.75  # m/s^2
    slow_speed: float = 0.03  # m/s for the last part of lowering
    slow_accel: float = 0.3
    tip_offset: float = 0.0  # m from TCP down to the fingertips (tool z)
    approach_clearance: float = 0.03  # m above the object top
    grasp_depth: float = 0.025  # m the fingertips go below the object top
    table_clearance: float = 0.006  # m the fingertips stay above the table
    open_width: float = 0.08
    width_min: float = 0.0
    preshape_margin: float = 0.022  # m added to the seen extent before descending
    close_increment: float = 0.002  # m per tick until the first touch
    max_increment: float = 0.004  # m, the guard's per-command limit
    touch_energy: float = 0.0004  # m: E above this is the first touch
    contact_threshold: float = 0.5  # c_t
    lost_threshold: float = 0.25  # c_t below this while holding: the object is gone
    grip_energy: float = 0.003  # m: the first (gentle) energy target
    max_grip_energy: float = 0.008  # m: the target is never raised beyond this
    slip_gain: float = 1.3  # the energy target grows by this factor after a slip
    energy_gain: float = 1.2  # m of goal per m of energy error per tick
    energy_band: float = 0.3  # relative: carrying, an energy up to (1 + band) * target is left alone
    settle_band: float = 0.1  # relative: the squeeze has settled within this of the target
    slip_drop: float = 0.05  # relative fall of the energy on the test lift that means a slip
    carry_slip_drop: float = 0.12  # the same while carrying (accelerations move the energy more)
    test_lift: float = 0.02  # m
    slip_distance: float = 0.004  # m the object may lag the gripper on the test lift
    touchdown_force: float = 0.25  # N: the load on the gripper falls by this much -> on the table
    final_approach: float = 0.025  # m above the place height where lowering slows down
    touchdown_backoff: float = 0.003  # m up after a touchdown (the arm's lag)
    lift_height: float = 0.08  # m above the grasp height
    place_offset: tuple[float, float] = DEFAULT_PLACE_OFFSET
    transport: bool = True  # False: lift and hold (the foundation's grasp-and-lift)
    place_clearance: float = 0.002  # m above the grasp height when releasing
    retreat_height: float = 0.06
    hold_s: float = 1.0
    max_attempts: int = 3  # grasps (first + re-grasps) before giving up
    max_slips: int = 3
    table_z: float = 0.0
    search_lo: tuple[float, float, float] = (-0.30, -0.55, 0.004)
    search_hi: tuple[float, float, float] = (0.30, -0.10, 0.30)
    max_close_width: float = 0.0005  # closing to this opening without a touch: nothing is there


def trapezoid(start: FloatArray, goal: FloatArray, v: float, a: float, dt: float) -> FloatArray:
    """Positions (k, 3) along a straight line with a trapezoidal speed profile, sampled at dt,
    excluding the start and ending exactly at the goal."""
    d = goal - start
    dist = float(np.linalg.norm(d))
    if dist < 1e-6:
        return goal.reshape(1, 3).copy()
    t_acc = v / a
    if a * t_acc**2 > dist:  # triangular
        t_acc = float(np.sqrt(dist / a))
        v = a * t_acc
        total = 2 * t_acc
    else:
        total = 2 * t_acc + (dist - a * t_acc**2) / v
    ts = np.arange(dt, total + dt, dt)
    s = np.empty_like(ts)
    for i, t in enumerate(ts):
        if t >= total:
            s[i] = dist
        elif t < t_acc:
            s[i] = 0.5 * a * t * t
        elif t > total - t_acc:
            r = total - t
            s[i] = dist - 0.5 * a * r * r
        else:
            s[i] = 0.5 * a * t_acc**2 + v * (t - t_acc)
    out: FloatArray = start + np.outer(s / dist, d)
    return out


@dataclass(frozen=True, slots=True)
class Sighting:
    """The object as the global camera sees it (base frame)."""

    x: float
    y: float
    top: float
    half_x: float  # half extent along x (the closing axis)
    half_y: float


def roi_points(view: CameraView, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Points of the depth image inside the box [lo, hi] (base frame), back-projecting only the
    pixels the box can project to."""
    T_cam_parent = np.linalg.inv(view.T_parent_cam)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pc = corners @ T_cam_parent[:3, :3].T + T_cam_parent[:3, 3]
    depth = view.frame.depth
    h, w = depth.shape
    if np.any(pc[:, 2] <= 1e-3):
        u0, v0, u1, v1 = 0, 0, w, h
    else:
        u = view.K[0, 0] * pc[:, 0] / pc[:, 2] + view.K[0, 2]
        v = view.K[1, 1] * pc[:, 1] / pc[:, 2] + view.K[1, 2]
        u0, u1 = max(0, int(np.floor(u.min())) - 1), min(w, int(np.ceil(u.max())) + 2)
        v0, v1 = max(0, int(np.floor(v.min())) - 1), min(h, int(np.ceil(v.max())) + 2)
        if u0 >= u1 or v0 >= v1:
            return np.zeros((0, 3))
    K = view.K.copy()
    K[0, 2] -= u0
    K[1, 2] -= v0
    pts = backproject(depth[v0:v1, u0:u1], K, view.T_parent_cam)
    return crop(pts, lo, hi)


class ScriptedGrasp:
    name = "scripted-grasp"
    inline = True

    def __init__(self, params: GraspParams) -> None:
        self.p = params
        self.reset(0)

    @property
    def camera_roles(self) -> tuple[str, ...]:
        """The views the next prediction reads: the global depth while it looks for the object
        or checks its base on the table, none otherwise."""
        return ("global",) if self.phase in _READS_GLOBAL else ()

    def reset(self, seed: int) -> None:
        self.phase = Phase.LOCATE
        self._plan: FloatArray | None = None  # (k, 6) poses
        self._plan_t0 = 0.0
        self._phase_t0 = 0.0
        self._orientation: FloatArray = np.zeros(3)
        self._oriented = False
        self._target: Sighting | None = None
        self._place_xy: FloatArray | None = None
        self._grasp_z = math.nan  # TCP z while grasping
        self._safe_z = math.nan  # TCP z clear of everything
        self._goal = math.nan  # absolute gripper goal the last increment set
        self._e_target = self.p.grip_energy
        self._settled = 0
        self._attempts = 0
        self._slips = 0
        self._base0: float | None = None  # base height before the test lift
        self._fz_ref = math.nan  # vertical contact force on the gripper while carrying
        self._final = False  # lowering: in the slow last part
        self._touch = 0  # consecutive ticks the load on the fingers has dropped (touchdown)
        self._fz_hist: list[float] = []
        self._pre_slip = (-math.inf, self.p.grip_energy)  # (time, target before) of the last carry slip
        self._e_ref = math.nan  # the energy the squeeze settled at
        self._tested = False  # the test lift passed for this grasp
        self._release_w0 = math.nan
        self._locate_tries = 0
        self.failure = ""
        self.regrasps = 0

    @property
    def energy_target(self) -> float:
        """The energy (m) the controller squeezes to now: ``grip_energy`` until a slip raised it."""
        return self._e_target

    # ------------------------------------------------------------------ perception helpers
    def _search_box(self, obs: Observation) -> tuple[FloatArray, FloatArray]:
        lo = np.array(self.p.search_lo, dtype=np.float64)
        lo[2] = self.p.table_z + self.p.search_lo[2]
        hi = np.array(self.p.search_hi, dtype=np.float64)
        # the gripper itself is in view: keep only what lies below the fingertips
        tips_z = obs.arm[-1].tcp_pose[2] - self.p.tip_offset
        hi[2] = min(hi[2], tips_z - 0.015)
        return lo, hi

    def _locate(self, obs: Observation) -> Sighting | None:
        """The object in the global depth: a coarse pass over the workspace (every 3rd pixel),
        then every pixel of a box around what it found (a few ms: the policy runs inline)."""
        view = obs.cameras.get("global")
        if view is None:
            return None
        lo, hi = self._search_box(obs)
        coarse = crop(backproject(view.frame.depth, view.K, view.T_parent_cam, stride=3), lo, hi)
        if coarse.shape[0] < 2:  # a thin object between the sampled pixels: look at all of them
            coarse = crop(backproject(view.frame.depth, view.K, view.T_parent_cam), lo, hi)
        if coarse.shape[0] < 2:
            return None
        top0 = float(np.max(coarse[:, 2]))
        seed = coarse[coarse[:, 2] > top0 - 0.01]
        c0 = np.median(seed[:, :2], axis=0)
        box_lo = np.array([c0[0] - 0.07, c0[1] - 0.07, lo[2]])
        box_hi = np.array([c0[0] + 0.07, c0[1] + 0.07, hi[2]])
        pts = roi_points(view, np.maximum(box_lo, lo), np.minimum(box_hi, hi))
        if pts.shape[0] < 6:
            return None
        top = float(np.percentile(pts[:, 2], 98))
        # the centre from the top face only: the faces below it are seen from one side
        upper = pts[pts[:, 2] > top - 0.003]
        if upper.shape[0] < 4:
            upper = pts[pts[:, 2] > top - 0.01]
        cx, cy = float(np.median(upper[:, 0])), float(np.median(upper[:, 1]))
        # the object's extent from its upper half, near the centre (holders and decals are lower)
        z_cut = self.p.table_z + 0.5 * (top - self.p.table_z)
        near = pts[(pts[:, 2] > z_cut) & (np.abs(pts[:, 0] - cx) < 0.06) & (np.abs(pts[:, 1] - cy) < 0.06)]
        if near.shape[0] < 4:
            near = upper
        hx = 0.5 * float(np.percentile(near[:, 0], 99) - np.percentile(near[:, 0], 1))
        hy = 0.5 * float(np.percentile(near[:, 1], 99) - np.percentile(near[:, 1], 1))
        return Sighting(cx, cy, top, hx, hy)

    def _base_height(self, obs: Observation) -> float | None:
        """Height of the object's lowest visible point in its footprint (global depth), below
        the fingertips; None when nothing is seen there."""
        view = obs.cameras.get("global")
        tgt = self._target
        if view is None or tgt is None:
            return None
        m = 0.001
        z0 = self.p.table_z
        tips_z = obs.arm[-1].tcp_pose[2] - self.p.tip_offset
        top = min(z0 + self.p.test_lift + 0.012, tips_z - 0.004)
        if top <= z0 + 0.004:
            return None
        lo = np.array([tgt.x - tgt.half_x - m, tgt.y - tgt.half_y - m, z0 + 0.002])
        hi = np.array([tgt.x + tgt.half_x + m, tgt.y + tgt.half_y + m, top])
        pts = roi_points(view, lo, hi)
        if pts.shape[0] < 4:
            return None
        return float(np.percentile(pts[:, 2], 2))

    # ------------------------------------------------------------------ motion helpers
    def _start_move(self, obs: Observation, goal_xyz: FloatArray, phase: Phase, *, slow: bool = False) -> None:
        cur = obs.arm[-1].tcp_pose
        v, a = (self.p.slow_speed, self.p.slow_accel) if slow else (self.p.speed, self.p.accel)
        pos = trapezoid(cur[:3].copy(), goal_xyz, v, a, self.p.dt)
        rot = np.repeat(self._orientation.reshape(1, 3), pos.shape[0], axis=0)
        self._plan = np.concatenate([pos, rot], axis=1)
        self._plan_t0 = obs.t + self.p.dt
        self._enter(phase, obs.t)

    def _enter(self, phase: Phase, t: float) -> None:
        if phase != self.phase:
            log.info("scripted_grasp.phase", phase=phase.value, t=round(t, 3))
        self.phase = phase
        self._phase_t0 = t
        self._settled = 0

    def _chunk(self, obs: Observation, gripper_delta: float, *, done: bool = False) -> ActionChunk:
        k = self.p.n_steps
        t0 = obs.t + self.p.dt
        if self._plan is None:
            hold = obs.arm[-1].tcp_pose.copy()
            hold[3:] = self._orientation
            poses = np.repeat(hold.reshape(1, 6), k, axis=0)
        else:
            idx = np.floor((t0 + self.p.dt * np.arange(k) - self._plan_t0) / self.p.dt + 0.5).astype(int)
            idx = np.clip(idx, 0, self._plan.shape[0] - 1)
            poses = self._plan[idx]
        delta = float(np.clip(gripper_delta, -self.p.max_increment, self.p.max_increment))
        if abs(delta) >= 1e-4:
            self._goal = obs.gripper[-1].width + delta
        deltas = np.zeros(k)
        deltas[0] = delta
        return ActionChunk(
            t0=t0, dt=self.p.dt, arm_poses=poses, gripper_deltas=deltas, done=done, label=self.phase.value
        )

    def _plan_finished(self, obs: Observation, tol: float = 0.004) -> bool:
        if self._plan is None:
            return True
        end = self._plan[-1, :3]
        return obs.t >= self._plan_t0 + self.p.dt * (self._plan.shape[0] - 1) and bool(
            np.linalg.norm(obs.arm[-1].tcp_pose[:3] - end) < tol
        )

    def _tcp(self, obs: Observation) -> FloatArray:
        out: FloatArray = obs.arm[-1].tcp_pose[:3].copy()
        return out

    # ------------------------------------------------------------------ gripper helpers
    def _toward(self, width: float, goal_width: float) -> float:
        """Increment that moves the opening toward ``goal_width`` (one command at most)."""
        return float(np.clip(goal_width - width, -self.p.max_increment, self.p.max_increment))

    def _regulate(self, width: float, energy: float) -> float:
        """Move the absolute goal with the energy error; returns the increment to send."""
        p = self.p
        if not math.isfinite(self._goal):
            self._goal = width
        err = self._e_target - energy
        step = float(np.clip(p.energy_gain * err, -0.0015, 0.001))
        self._goal = max(p.width_min - 0.002, self._goal - step)
        return self._goal - width

    def _hold(self, width: float, energy: float, obs_t: float) -> float:
        """Keep the grip while carrying: no correction inside the band; an energy that falls
        below the settled value means the object slides, so the target is raised (once per
        slip, up to ``max_grip_energy``); an energy far above the target is eased."""
        p = self.p
        if math.isfinite(self._e_ref):
            if energy < (1.0 - p.carry_slip_drop) * self._e_ref and self._e_target < p.max_grip_energy:
                self._pre_slip = (obs_t, self._e_target)
                self._e_target = min(p.max_grip_energy, self._e_target * p.slip_gain)
                self._e_ref = math.nan
                log.info(
                    "scripted_grasp.slip", why="energy fell while carrying", energy_target=round(self._e_target, 5)
                )
            elif energy <= (1.0 + p.energy_band) * self._e_target:
                return self._goal - width if math.isfinite(self._goal) else 0.0
        delta = self._regulate(width, energy)
        if not math.isfinite(self._e_ref) and abs(energy - self._e_target) <= p.settle_band * self._e_target:
            self._e_ref = energy
        return delta

    # ------------------------------------------------------------------ policy
    def predict(self, obs: Observation) -> ActionChunk:
        p = self.p
        c = float(obs.c_window[-1]) if obs.c_window.size else 0.0
        energy = obs.perception[-1].energy if obs.perception else 0.0
        if not math.isfinite(energy):
            energy = 0.0
        width = obs.gripper[-1].width
        if not self._oriented:
            self._orientation = obs.arm[-1].tcp_pose[3:].copy()
            self._oriented = True
        ph = self.phase
        if ph == Phase.LOCATE:
            return self._do_locate(obs, width)
        tgt = self._target
        if tgt is None:
            self.failure = "no object located"
            self._enter(Phase.FAILED, obs.t)
            return self._chunk(obs, 0.0, done=True)
        if ph == Phase.APPROACH:
            pre = min(p.open_width, 2 * tgt.half_x + p.preshape_margin)
            if self._plan_finished(obs) and abs(width - pre) < 0.002:
                tip_z = max(tgt.top - p.grasp_depth, p.table_z + p.table_clearance)
                self._grasp_z = tip_z + p.tip_offset
                self._start_move(obs, np.array([tgt.x, tgt.y, self._grasp_z]), Phase.DESCEND)
            return self._chunk(obs, self._toward(width, pre))
        if ph == Phase.DESCEND:
            if self._plan_finished(obs):
                self._enter(Phase.CLOSE, obs.t)
            return self._chunk(obs, 0.0)
        if ph == Phase.CLOSE:
            if energy >= p.touch_energy or c > p.contact_threshold:
                self._goal = width if not math.isfinite(self._goal) else self._goal
                self._enter(Phase.SQUEEZE, obs.t)
                return self._chunk(obs, self._regulate(width, energy))
            if width <= max(p.width_min, p.max_close_width) + 1e-4:
                return self._lost(obs, f"closed to {width * 100:.1f} cm without contact")
            return self._chunk(obs, -p.close_increment)
        if ph == Phase.SQUEEZE:
            delta = self._regulate(width, energy)
            if c > p.contact_threshold and abs(energy - self._e_target) <= p.settle_band * self._e_target:
                self._settled += 1
            else:
                self._settled = 0
            if self._settled >= 2 or (obs.t - self._phase_t0 > 2.0 and c > p.contact_threshold):
                self._e_ref = energy
                if p.transport and self._slips < p.max_slips and not self._tested:
                    self._base0 = self._base_height(obs)
                    self._start_move(obs, self._tcp(obs) + np.array([0.0, 0.0, p.test_lift]), Phase.TEST_LIFT)
                    return self._chunk(obs, 0.0)  # the goal stays where the squeeze left it
                self._start_move(obs, np.array([tgt.x, tgt.y, self._grasp_z + p.lift_height]), Phase.LIFT)
            elif obs.t - self._phase_t0 > 2.0:
                return self._lost(obs, f"squeezed to {width * 100:.1f} cm without a stable contact")
            return self._chunk(obs, delta)
        if ph == Phase.REOPEN:
            # the object stayed on the table: let go, go back down, close with a firmer target
            if c < p.lost_threshold and width >= self._release_w0 + 0.004:
                self._start_move(obs, np.array([tgt.x, tgt.y, self._grasp_z]), Phase.DESCEND)
                self._goal = math.nan
                return self._chunk(obs, 0.0)
            # open until the fingers no longer feel it (a firm grip needs more than a few mm)
            return self._chunk(obs, self._toward(width, min(p.open_width, width + 0.003)))
        if ph == Phase.TEST_LIFT:
            # the goal is frozen: a falling energy means the object slides in the fingers
            if c < p.lost_threshold:
                return self._slipped(obs, width, "contact lost on the test lift")
            if energy < (1.0 - p.slip_drop) * self._e_ref:
                return self._slipped(obs, width, f"energy fell {energy * 1e3:.2f} < {self._e_ref * 1e3:.2f} mm")
            if self._plan_finished(obs):
                self._settled += 1
                if self._settled >= 3:
                    base = self._base_height(obs)
                    # a base first seen well above the table sits in a holder or is hidden: no verdict
                    if self._base0 is not None and base is not None and self._base0 < p.table_z + 0.005:
                        # standing on the table, its base is at the table (the lowest visible
                        # point is the band's floor); lifted, the lowest visible point is its base
                        rose = obs.arm[-1].tcp_pose[2] - self._grasp_z
                        slid = rose - (base - p.table_z)
                        if slid > p.slip_distance:
                            why = f"the object rose {(rose - slid) * 1e3:.1f} of {rose * 1e3:.1f} mm"
                            return self._slipped(obs, width, why)
                    self._tested = True
                    self._start_move(obs, np.array([tgt.x, tgt.y, self._grasp_z + p.lift_height]), Phase.LIFT)
            return self._chunk(obs, 0.0)
        # ---------------------------------------------------------- holding the object
        if ph in (Phase.LIFT, Phase.TRANSPORT, Phase.LOWER, Phase.HOLD):
            if c < p.lost_threshold:
                return self._lost(obs, f"contact lost during {ph.value}")
            delta = self._hold(width, energy, obs.t)
            if ph == Phase.TRANSPORT:
                self._fz_hist.append(float(obs.arm[-1].tcp_force[2]))
                del self._fz_hist[:-5]
            if ph == Phase.LIFT and self._plan_finished(obs):
                if p.transport:
                    pl = self._place_xy if self._place_xy is not None else np.array([tgt.x, tgt.y])
                    self._start_move(obs, np.array([pl[0], pl[1], self._grasp_z + p.lift_height]), Phase.TRANSPORT)
                else:
                    self._enter(Phase.HOLD, obs.t)
            elif ph == Phase.TRANSPORT and self._plan_finished(obs):
                goal = self._tcp(obs)
                goal[2] = self._grasp_z + p.place_clearance + p.final_approach
                self._start_move(obs, goal, Phase.LOWER)
                # the object's weight on the fingers (the contact force reading is noisy: a median)
                self._fz_ref = float(np.median(self._fz_hist)) if self._fz_hist else 0.0
                self._final = False
                self._touch = 0
            elif ph == Phase.LOWER:
                fz = float(obs.arm[-1].tcp_force[2])
                over = fz - self._fz_ref > max(p.touchdown_force, 0.5 * abs(self._fz_ref))
                self._touch = self._touch + 1 if over else 0
                # slow last part: one reading is enough (pushing on, the object would wedge
                # into the fingers); the fast part accelerates, so there it takes two
                if self._touch >= (1 if self._final else 2):
                    log.info("scripted_grasp.touchdown", fz=round(fz, 3), ref=round(self._fz_ref, 3))
                    # back off what the arm still travels after the reading, and let go
                    self._release_w0 = width
                    self._start_move(obs, self._tcp(obs) + np.array([0.0, 0.0, p.touchdown_backoff]), Phase.RELEASE)
                    return self._chunk(obs, self._toward(width, width + p.max_increment))
                elif self._plan_finished(obs, tol=0.002):
                    if not self._final:  # the last part slowly, until the object lands or the height is reached
                        self._final = True
                        goal = self._tcp(obs)
                        goal[2] = self._grasp_z + p.place_clearance
                        self._start_move(obs, goal, Phase.LOWER, slow=True)
                    else:
                        self._release_w0 = width
                        self._enter(Phase.RELEASE, obs.t)
            elif ph == Phase.HOLD and obs.t - self._phase_t0 >= p.hold_s:
                self._enter(Phase.DONE, obs.t)
                return self._chunk(obs, 0.0, done=True)
            return self._chunk(obs, delta)
        if ph == Phase.RELEASE:
            if c < 0.2 and width >= self._release_w0 + 0.008:
                self._start_move(obs, self._tcp(obs) + np.array([0.0, 0.0, p.retreat_height]), Phase.RETREAT)
            return self._chunk(obs, self._toward(width, min(p.open_width, self._release_w0 + 0.02)))
        if ph == Phase.RETREAT:
            if self._plan_finished(obs):
                self._enter(Phase.DONE, obs.t)
                return self._chunk(obs, 0.0, done=True)
            return self._chunk(obs, 0.0)
        if ph == Phase.RECOVER:
            if self._plan_finished(obs) and width >= p.open_width - 0.003:
                self._enter(Phase.LOCATE, obs.t)
                self._plan = None
            return self._chunk(obs, self._toward(width, p.open_width))
        return self._chunk(obs, 0.0, done=True)

    def _do_locate(self, obs: Observation, width: float) -> ActionChunk:
        p = self.p
        sighting = self._locate(obs)
        if sighting is None:
            self._locate_tries += 1
            if self._locate_tries > 20:
                self.failure = "no object seen by the global camera"
                self._enter(Phase.FAILED, obs.t)
                return self._chunk(obs, 0.0, done=True)
            return self._chunk(obs, self._toward(width, p.open_width))
        self._locate_tries = 0
        self._target = sighting
        self._attempts += 1
        if self._place_xy is None:
            self._place_xy = np.array([sighting.x + p.place_offset[0], sighting.y + p.place_offset[1]])
        self._e_target = max(self._e_target, p.grip_energy)
        self._slips = 0
        self._tested = False
        self._goal = math.nan
        log.info(
            "scripted_grasp.located",
            x=round(sighting.x, 4),
            y=round(sighting.y, 4),
            top=round(sighting.top, 4),
            extent_x=round(2 * sighting.half_x, 4),
            attempt=self._attempts,
        )
        clear_z = sighting.top + p.approach_clearance + p.tip_offset
        self._safe_z = max(clear_z, self._safe_z) if math.isfinite(self._safe_z) else clear_z
        self._start_move(obs, np.array([sighting.x, sighting.y, clear_z]), Phase.APPROACH)
        pre = min(p.open_width, 2 * sighting.half_x + p.preshape_margin)
        return self._chunk(obs, self._toward(width, pre))

    def _slipped(self, obs: Observation, width: float, why: str) -> ActionChunk:
        p = self.p
        self._slips += 1
        self._e_target = min(p.max_grip_energy, self._e_target * p.slip_gain)
        log.info("scripted_grasp.slip", why=why, energy_target=round(self._e_target, 5), slips=self._slips)
        self._release_w0 = width
        self._plan = None
        self._enter(Phase.REOPEN, obs.t)
        return self._chunk(obs, self._toward(width, width + 0.006))

    def _lost(self, obs: Observation, why: str) -> ActionChunk:
        p = self.p
        if self._attempts >= p.max_attempts:
            self.failure = why
            log.info("scripted_grasp.give_up", why=why, attempts=self._attempts)
            self._enter(Phase.FAILED, obs.t)
            return self._chunk(obs, 0.0, done=True)
        self.regrasps += 1
        t_slip, e_before = self._pre_slip
        if obs.t - t_slip <= 0.2:
            self._e_target = e_before  # the energy fell because the object was leaving, not sliding
        log.info("scripted_grasp.lost", why=why, attempt=self._attempts)
        up = self._tcp(obs)
        up[2] = max(up[2], self._safe_z + 0.03)
        self._start_move(obs, up, Phase.RECOVER)
        self._goal = math.nan
        return self._chunk(obs, self._toward(obs.gripper[-1].width, p.open_width))


def tcp_to_fingertip(cfg: Config, hal: Hal) -> float:
    """Metres along the tool axis from the TCP to the fingertips: ``policy.tcp_to_fingertip``, or
    the simulator's geometry when it is not set (required on real hardware)."""
    tip = cfg.policy.tcp_to_fingertip
    if tip is not None:
        return float(tip)
    world = hal.extras.get("sim_world")
    if world is None:
        raise ValueError("policy.tcp_to_fingertip must be set for real hardware (metres from TCP to fingertips)")
    return float(cast(Any, world).tcp_to_fingertip())


def scripted_grasp_for(
    cfg: Config, hal: Hal, *, place_offset: tuple[float, float] = DEFAULT_PLACE_OFFSET, transport: bool = True
) -> ScriptedGrasp:
    """The grasp expert with its parameters taken from the service configuration."""
    tip = tcp_to_fingertip(cfg, hal)
    g = cfg.hal.gripper
    ws = cfg.safety.workspace
    return ScriptedGrasp(
        GraspParams(
            dt=cfg.runtime.period,
            n_steps=cfg.policy.n_action_steps,
            speed=min(0.2, cfg.safety.max_tcp_speed * 0.8),
            accel=min(0.75, cfg.safety.max_tcp_accel * 0.5),
            tip_offset=tip,
            open_width=g.width_max * 0.95,
            width_min=g.width_min,
            close_increment=cfg.policy.close_increment,
            max_increment=cfg.safety.max_gripper_increment,
            contact_threshold=cfg.policy.contact_threshold,
            grip_energy=cfg.policy.grip_energy,
            max_grip_energy=min(0.008, 0.8 * cfg.safety.max_deformation_energy),
            lift_height=cfg.task.lift_height,
            place_offset=place_offset,
            transport=transport,
            table_z=cfg.hal.sim.table_height,
            search_lo=(ws.min[0], ws.min[1], 0.004),
            search_hi=(ws.max[0], ws.max[1], ws.max[2]),
            max_close_width=g.width_min + 0.0005,
        )
    )
