"""Scripted grasp controller: approach, close by increments until contact, squeeze, lift, hold.

It uses only what the robot observes at run time: the global camera's depth (to find the
object on the table), the measured TCP pose and gripper opening, and the contact confidence
c_t and deformation energy from perception. It never reads the object's true size or pose.

Phases:
  LOCATE  -> find the object's top and centre in the global point cloud
  APPROACH-> move above it with the gripper open
  DESCEND -> lower the fingertips to grasp height
  CLOSE   -> close by ``close_increment`` per tick until c_t > contact_threshold
  SQUEEZE -> keep closing by smaller increments until the energy reaches ``grip_energy``
  LIFT    -> raise by ``lift_height``; the gripper holds (zero increments)
  HOLD    -> wait ``hold_s``, then report done
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import structlog

from hw.types import FloatArray
from vista_rt.perception.pointcloud import backproject, crop
from vista_rt.policy.base import ActionChunk, Observation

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
    LIFT = "lift"
    HOLD = "hold"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class GraspParams:
    dt: float = 0.05
    n_steps: int = 8
    speed: float = 0.12  # m/s cruise
    accel: float = 0.6  # m/s^2
    tip_offset: float = 0.12  # m from TCP down to the fingertips (tool z)
    approach_clearance: float = 0.05  # m above the object top
    grasp_depth: float = 0.025  # m the fingertips go below the object top
    table_clearance: float = 0.006  # m the fingertips stay above the table
    open_width: float = 0.08
    close_increment: float = 0.002
    squeeze_increment: float = 0.0005
    contact_threshold: float = 0.5
    grip_energy: float = 0.003  # m, target E_spatial while holding
    lift_height: float = 0.10
    hold_s: float = 1.0
    table_z: float = 0.0
    search_lo: tuple[float, float, float] = (-0.30, -0.55, 0.004)
    search_hi: tuple[float, float, float] = (0.30, -0.10, 0.30)
    max_close_width: float = 0.0  # give up closing below this opening (nothing between the fingers)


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


class ScriptedGrasp:
    name = "scripted-grasp"
    inline = True

    def __init__(self, params: GraspParams) -> None:
        self.p = params
        self.phase = Phase.LOCATE
        self._plan: FloatArray | None = None  # (k, 6) poses
        self._plan_t0 = 0.0
        self._phase_t0 = 0.0
        self._orientation: FloatArray = np.zeros(3)
        self._target: FloatArray | None = None
        self.failure = ""

    def reset(self, seed: int) -> None:
        self.phase = Phase.LOCATE
        self._plan = None
        self._target = None
        self.failure = ""

    # ------------------------------------------------------------------ helpers
    def _locate(self, obs: Observation) -> FloatArray | None:
        view = obs.cameras.get("global")
        if view is None:
            return None
        pts = backproject(view.frame.depth, view.K, view.T_parent_cam, stride=2)
        lo = np.array(self.p.search_lo, dtype=np.float64)
        lo[2] = self.p.table_z + self.p.search_lo[2]
        hi = np.array(self.p.search_hi, dtype=np.float64)
        # the gripper itself is in view: keep only what lies below the fingertips
        tips_z = obs.arm[-1].tcp_pose[2] - self.p.tip_offset
        hi[2] = min(hi[2], tips_z - 0.015)
        pts = crop(pts, lo, hi)
        if pts.shape[0] < 10:
            return None
        top = float(np.percentile(pts[:, 2], 98))
        upper = pts[pts[:, 2] > top - 0.01]
        cx, cy = np.median(upper[:, 0]), np.median(upper[:, 1])
        return np.array([cx, cy, top])

    def _start_move(self, obs: Observation, goal_xyz: FloatArray, phase: Phase) -> None:
        cur = obs.arm[-1].tcp_pose
        pos = trapezoid(cur[:3].copy(), goal_xyz, self.p.speed, self.p.accel, self.p.dt)
        rot = np.repeat(self._orientation.reshape(1, 3), pos.shape[0], axis=0)
        self._plan = np.concatenate([pos, rot], axis=1)
        self._plan_t0 = obs.t + self.p.dt
        self._enter(phase, obs.t)

    def _enter(self, phase: Phase, t: float) -> None:
        if phase != self.phase:
            log.info("scripted_grasp.phase", phase=phase.value, t=round(t, 3))
        self.phase = phase
        self._phase_t0 = t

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
        deltas = np.zeros(k)
        deltas[0] = gripper_delta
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

    # ------------------------------------------------------------------ policy
    def predict(self, obs: Observation) -> ActionChunk:
        p = self.p
        c = float(obs.c_window[-1]) if obs.c_window.size else 0.0
        energy = obs.perception[-1].energy if obs.perception else 0.0
        width = obs.gripper[-1].width
        if self.phase == Phase.LOCATE:
            self._orientation = obs.arm[-1].tcp_pose[3:].copy()
            target = self._locate(obs)
            if target is None:
                return self._chunk(obs, 0.0)
            self._target = target
            log.info("scripted_grasp.located", x=round(target[0], 4), y=round(target[1], 4), top=round(target[2], 4))
            above = np.array([target[0], target[1], target[2] + p.approach_clearance + p.tip_offset])
            self._start_move(obs, above, Phase.APPROACH)
            return self._chunk(obs, p.open_width - width)
        if self._target is None:
            self._enter(Phase.FAILED, obs.t)
            return self._chunk(obs, 0.0, done=True)
        tgt = self._target
        if self.phase == Phase.APPROACH:
            if self._plan_finished(obs):
                tip_z = max(tgt[2] - p.grasp_depth, p.table_z + p.table_clearance)
                self._start_move(obs, np.array([tgt[0], tgt[1], tip_z + p.tip_offset]), Phase.DESCEND)
            return self._chunk(obs, p.open_width - width)
        if self.phase == Phase.DESCEND:
            if self._plan_finished(obs):
                self._enter(Phase.CLOSE, obs.t)
            return self._chunk(obs, 0.0)
        if self.phase == Phase.CLOSE:
            if c > p.contact_threshold:
                self._enter(Phase.SQUEEZE, obs.t)
                return self._chunk(obs, 0.0)
            if width <= p.max_close_width + 1e-4:
                self.failure = f"closed to {width * 100:.1f} cm without contact"
                self._enter(Phase.FAILED, obs.t)
                return self._chunk(obs, 0.0, done=True)
            return self._chunk(obs, -p.close_increment)
        if self.phase == Phase.SQUEEZE:
            if energy >= p.grip_energy or obs.t - self._phase_t0 > 2.0:
                cur = obs.arm[-1].tcp_pose[:3].copy()
                self._start_move(obs, cur + np.array([0.0, 0.0, p.lift_height]), Phase.LIFT)
                return self._chunk(obs, 0.0)
            return self._chunk(obs, -p.squeeze_increment)
        if self.phase == Phase.LIFT:
            if self._plan_finished(obs):
                self._enter(Phase.HOLD, obs.t)
            return self._chunk(obs, 0.0)
        if self.phase == Phase.HOLD:
            done = obs.t - self._phase_t0 >= p.hold_s
            if done:
                self._enter(Phase.DONE, obs.t)
            return self._chunk(obs, 0.0, done=done)
        return self._chunk(obs, 0.0, done=True)


def scripted_grasp_for(cfg: Config, hal: Hal) -> ScriptedGrasp:
    """The grasp controller with its parameters taken from the service configuration."""
    tip = cfg.policy.tcp_to_fingertip
    if tip is None:
        world = hal.extras.get("sim_world")
        if world is None:
            raise ValueError("policy.tcp_to_fingertip must be set for real hardware (metres from TCP to fingertips)")
        tip = float(cast(Any, world).tcp_to_fingertip())
    g = cfg.hal.gripper
    ws = cfg.safety.workspace
    return ScriptedGrasp(
        GraspParams(
            dt=cfg.runtime.period,
            n_steps=cfg.policy.n_action_steps,
            speed=min(0.12, cfg.safety.max_tcp_speed * 0.8),
            accel=min(0.6, cfg.safety.max_tcp_accel * 0.5),
            tip_offset=tip,
            open_width=g.width_max * 0.95,
            close_increment=cfg.policy.close_increment,
            contact_threshold=cfg.policy.contact_threshold,
            grip_energy=cfg.policy.grip_energy,
            lift_height=cfg.task.lift_height,
            table_z=cfg.hal.sim.table_height,
            search_lo=(ws.min[0], ws.min[1], 0.004),
            search_hi=(ws.max[0], ws.max[1], ws.max[2]),
            max_close_width=g.width_min + 0.002,
        )
    )
