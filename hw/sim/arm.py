"""Simulated UR3: the controller that runs inside the physics step, and the Arm device.

:class:`ArmController` plays the UR controller. At its control rate it samples the waypoint
interpolator (:class:`hw.interp.PoseInterpolator`, waypoints in runtime-clock time) and passes
the result through :class:`hw.interp.RateLimiter` with the arm's TCP speed/acceleration
limits; between control ticks the mocap target that carries the gripper moves linearly
between consecutive setpoints. The gripper is welded to that mocap body, so contacts push
back with real physics: when the net contact force on the gripper exceeds
``protective_stop_force`` the controller latches a protective stop and holds the measured
pose. The robot-side watchdog (``setWatchdog``/``kickWatchdog``) stops the control script when
not kicked in time, in sim time.

:class:`SimArm` plays ur_rtde: every call runs on the device's worker thread and is awaited
with a timeout, so even an injected hang never blocks the event loop.
"""

from __future__ import annotations

import asyncio
import collections
import math
import threading
from typing import TYPE_CHECKING, Self

import mujoco
import numpy as np
import structlog

from hw.commands import Approved, require_approved
from hw.config import SimArmConfig
from hw.errors import HalConfigError, HalConnectionError, ProtectiveStopError
from hw.interfaces import Arm, ServoCommand
from hw.interp import PoseInterpolator, RateLimiter, matrix_to_pose, pose_to_matrix
from hw.registry import BuildContext
from hw.sim import kinematics
from hw.sim.faults import DeviceWorker
from hw.types import ArmLimits, ArmState, DeviceInfo, FloatArray, RobotMode, SafetyMode, Waypoint

if TYPE_CHECKING:
    from hw.sim.world import SimWorld

log = structlog.get_logger(__name__)

# The UR CB3 controller runs at 125 Hz; the interpolator and rate limiter are evaluated at
# this rate (hw.interp costs ~0.25 ms per evaluation, too much for every 2 ms physics step)
# and the mocap target is interpolated linearly in between.
CONTROL_PERIOD_S = 0.008
DEFAULT_CALL_TIMEOUT_S = 0.1
# In lockstep, virtual time stands still while a call is outstanding, so a wall-clock timeout
# only has to unblock a call that really hangs; a short one would make results depend on load.
LOCKSTEP_CALL_TIMEOUT_S = 2.0


def _quat(mat: FloatArray) -> FloatArray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat).reshape(9))
    return q


def _rotvec_quat(rv: FloatArray) -> FloatArray:
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[math.cos(angle / 2)], rv / angle * math.sin(angle / 2)])


def _quat_rotvec(q: FloatArray) -> FloatArray:
    w = float(q[0])
    v = q[1:] if w >= 0 else -q[1:]
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, abs(w))
    out: FloatArray = v / s * angle
    return out


def _same_rotation(a: FloatArray, b: FloatArray, tol: float = 1e-9) -> bool:
    return 1.0 - abs(float(np.dot(_rotvec_quat(a), _rotvec_quat(b)))) < tol


def _stopping_pose(pose: FloatArray, vel: FloatArray, limits: ArmLimits) -> FloatArray:
    """Where a setpoint moving at ``vel`` comes to rest when braking at the limits."""
    out = pose.copy()
    v = vel[:3]
    out[:3] = pose[:3] + v * float(np.linalg.norm(v)) / (2.0 * limits.max_tcp_accel)
    w = vel[3:]
    wn = float(np.linalg.norm(w))
    if wn > 1e-9:
        rot = w * wn / (2.0 * limits.max_tcp_angular_accel)
        R = pose_to_matrix(np.concatenate([np.zeros(3), rot]))[:3, :3] @ pose_to_matrix(pose)[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R
        out[3:] = matrix_to_pose(T)[3:]
    return out


class ArmController:
    """The simulated UR controller (runs with ``world.lock`` held, inside physics steps)."""

    def __init__(self, world: SimWorld, cfg: SimArmConfig) -> None:
        self.world = world
        self.cfg = cfg
        self.limits = ArmLimits(**cfg.limits.model_dump())
        self.control_steps = max(1, round(CONTROL_PERIOD_S / world.timestep))
        self.period = self.control_steps * world.timestep
        self.home = np.asarray(cfg.home_pose, dtype=np.float64)
        self._T_tcp_g = world.geometry.T_tcp_groot
        self._T_g_tcp: FloatArray = np.linalg.inv(self._T_tcp_g).astype(np.float64)
        self._q_tcp_g = _quat(self._T_tcp_g[:3, :3])
        self._q_g_tcp = _quat(self._T_g_tcp[:3, :3])
        self._ik_pose = np.full(6, np.nan)
        self._T_tcp_flange = world.geometry.T_tcp_flange
        self._cmd_lock = threading.Lock()
        self.interp = PoseInterpolator()
        self.rate = RateLimiter(self.limits, self.period)
        self._phase = 0
        self._prev_pos = np.zeros(3)
        self._prev_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._next_pos = np.zeros(3)
        self._next_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._path: tuple[FloatArray, FloatArray] | None = None  # mocap poses of this control period
        self._last_target = np.full(6, np.nan)
        self._resting = False
        self.safety_mode = SafetyMode.NORMAL
        self.program_running = True
        self.connected = True
        self.stop_reason = ""
        self.watchdog_period: float | None = None
        self.last_kick = 0.0
        self._frozen: ArmState | None = None
        self._joints: FloatArray | None = None
        self._ik_warned = False
        self._history: collections.deque[tuple[float, FloatArray, FloatArray, FloatArray]] = collections.deque(
            maxlen=max(2, math.ceil(cfg.state_latency_s / self.period) + 2)
        )

    # ------------------------------------------------------------------ poses
    def home_groot_matrix(self) -> FloatArray:
        out: FloatArray = pose_to_matrix(self.home) @ self._T_tcp_g
        return out

    def measured_tcp_matrix(self) -> FloatArray:
        d, b = self.world.data, self.world.groot_body
        T = np.eye(4)
        T[:3, :3] = d.xmat[b].reshape(3, 3)
        T[:3, 3] = d.xpos[b]
        out: FloatArray = T @ self._T_g_tcp
        return out

    def measured_tcp_pose(self) -> FloatArray:
        d, b = self.world.data, self.world.groot_body
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, d.xquat[b], self._q_g_tcp)
        pos = d.xpos[b] + d.xmat[b].reshape(3, 3) @ self._T_g_tcp[:3, 3]
        return np.concatenate([pos, _quat_rotvec(q)])

    def measured_tcp_speed(self) -> FloatArray:
        d, w = self.world.data, self.world
        qv = d.qvel[w.groot_dof : w.groot_dof + 6]
        R = d.xmat[w.groot_body].reshape(3, 3)
        omega = R @ qv[3:6]
        r = d.site_xpos[w.tcp_site] - d.xpos[w.groot_body]
        return np.concatenate([qv[:3] + np.cross(omega, r), omega])

    def _set_next(self, tcp_pose: FloatArray) -> None:
        """Mocap target (gripper-root pose) for a TCP setpoint (numpy only: runs at 125 Hz)."""
        q_tcp = _rotvec_quat(tcp_pose[3:])
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q_tcp)
        self._next_pos = tcp_pose[:3] + R.reshape(3, 3) @ self._T_tcp_g[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, q_tcp, self._q_tcp_g)
        self._next_quat = q
        self._path = None

    def _hold(self, tcp_pose: FloatArray) -> None:
        """Hold ``tcp_pose`` at rest from now on (queue dropped)."""
        now = self.world.host_time_of(self.world.time)
        with self._cmd_lock:
            self.interp.seed(now, tcp_pose)
        self.rate.reset(tcp_pose)
        self._last_target = tcp_pose.copy()
        self._set_next(tcp_pose)
        self._prev_pos, self._prev_quat = self._next_pos.copy(), self._next_quat.copy()
        self._path = None
        d = self.world.data
        d.mocap_pos[self.world.mocap_id] = self._next_pos
        d.mocap_quat[self.world.mocap_id] = self._next_quat

    def reset(self) -> None:
        """Episode reset: at home, at rest, NORMAL, script running; a watchdog that was set
        stays set (as on the robot) and counts from now."""
        self.safety_mode = SafetyMode.NORMAL
        self.program_running = True
        self.connected = True
        self.stop_reason = ""
        self.last_kick = self.world.time
        self._frozen = None
        self._joints = None
        self._ik_pose = np.full(6, np.nan)
        self._history.clear()
        self._phase = 0
        self._hold(self.measured_tcp_pose())

    # ------------------------------------------------------------------ physics step
    @property
    def motion_enabled(self) -> bool:
        return self.safety_mode.allows_motion

    def before_step(self) -> None:
        if self._phase == 0:
            self._control_tick()
        self._phase += 1
        if self._phase >= self.control_steps:
            self._phase = 0
        if self._resting:
            return
        if self._path is None:
            self._path = self._interpolate()
        k = (self._phase or self.control_steps) - 1
        d = self.world.data
        d.mocap_pos[self.world.mocap_id] = self._path[0][k]
        d.mocap_quat[self.world.mocap_id] = self._path[1][k]

    def _interpolate(self) -> tuple[FloatArray, FloatArray]:
        """Mocap poses of the physics steps of one control period, from the previous setpoint
        to the next (linear in position, normalised linear in the quaternion), computed once
        per period rather than at every step."""
        a = (np.arange(1, self.control_steps + 1, dtype=np.float64) / self.control_steps)[:, None]
        pos = (1.0 - a) * self._prev_pos + a * self._next_pos
        q0, q1 = self._prev_quat, self._next_quat
        if float(np.dot(q0, q1)) < 0.0:
            q1 = -q1
        quat = (1.0 - a) * q0 + a * q1
        quat /= np.sqrt(np.einsum("ij,ij->i", quat, quat))[:, None]
        return pos, quat

    def _control_tick(self) -> None:
        self._prev_pos, self._prev_quat = self._next_pos, self._next_quat
        self._path = None
        self._resting = False
        if self.cfg.state_latency_s > 0:
            self._history.append(
                (self.world.time, self.measured_tcp_pose(), self.measured_tcp_speed(), self.world.tcp_external_force())
            )
        if not self.motion_enabled:
            self._resting = True  # holding the pose latched by the stop
            return
        t_next = self.world.host_time_of(self.world.time + self.period)
        with self._cmd_lock:
            target = self.interp.sample(t_next)
        if np.array_equal(target, self._last_target) and self._at_rest_on(target):
            # at rest on the target: nothing to integrate, the mocap target stays put
            self._resting = bool(np.array_equal(self._prev_pos, self._next_pos))
            return
        self._last_target = target
        self._set_next(self.rate.step(target))

    def _at_rest_on(self, target: FloatArray) -> bool:
        if float(np.abs(self.rate.velocity).max()) > 1e-9:
            return False
        pose = self.rate.pose
        if float(np.abs(pose[:3] - target[:3]).max()) > 1e-9:
            return False
        return _same_rotation(pose[3:], target[3:])

    def after_step(self) -> None:
        w = self.world
        if w.gripper_force_norm > self.cfg.protective_stop_force and self.safety_mode != SafetyMode.PROTECTIVE_STOP:
            self.trip_protective_stop(
                f"TCP contact force {w.gripper_force_norm:.1f} N exceeds {self.cfg.protective_stop_force:.1f} N"
            )
        if self.watchdog_period is not None and self.program_running and w.time - self.last_kick > self.watchdog_period:
            self.program_running = False
            self.stop_reason = (
                f"robot-side watchdog: not kicked for {w.time - self.last_kick:.3f} s "
                f"(limit {self.watchdog_period:.3f} s); control script stopped"
            )
            log.warning("sim arm watchdog expired", reason=self.stop_reason, sim_time=round(w.time, 4))
            self._servo_stop()

    # ------------------------------------------------------------------ events
    def trip_protective_stop(self, reason: str) -> None:
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            return
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.program_running = False
        self.stop_reason = f"protective stop: {reason}"
        self._hold(self.measured_tcp_pose())
        log.warning("sim arm protective stop", reason=reason, sim_time=round(self.world.time, 4))

    def _servo_stop(self) -> None:
        pose = self.rate.pose
        stop = _stopping_pose(pose, self.rate.velocity, self.limits)
        now = self.world.host_time_of(self.world.time)
        with self._cmd_lock:
            self.interp.seed(now, stop)

    def disconnect(self) -> None:
        if not self.connected:
            return
        self._frozen = self.read_state()
        self.connected = False
        self._servo_stop()
        log.warning("sim arm disconnected (injected)", sim_time=round(self.world.time, 4))

    def reconnect(self) -> None:
        if self.connected:
            return
        self.connected = True
        self._frozen = None
        log.info("sim arm reconnected", sim_time=round(self.world.time, 4))

    # ------------------------------------------------------------------ device calls (worker thread)
    def _require_link(self) -> None:
        if not self.connected:
            raise HalConnectionError("RTDE connection to the controller lost", device="arm")

    def read_state(self) -> ArmState:
        w = self.world
        if not self.connected and self._frozen is not None:
            fz = self._frozen
            return ArmState(
                t_controller=fz.t_controller,
                t_host=w.clock.now(),
                tcp_pose=fz.tcp_pose.copy(),
                joints=fz.joints.copy(),
                tcp_speed=fz.tcp_speed.copy(),
                tcp_force=fz.tcp_force.copy(),
                safety_mode=fz.safety_mode,
                robot_mode=fz.robot_mode,
                program_running=fz.program_running,
                connected=False,
            )
        with w.lock:
            t = w.time
            if self.cfg.state_latency_s > 0 and self._history:
                wanted = t - self.cfg.state_latency_s
                entry = self._history[0]
                for e in self._history:
                    if e[0] <= wanted:
                        entry = e
                t, pose, speed, force = entry
            else:
                pose = self.measured_tcp_pose()
                speed = self.measured_tcp_speed()
                force = w.tcp_external_force()
            safety, running = self.safety_mode, self.program_running
        joints = self._ik(pose)
        return ArmState(
            t_controller=t,
            t_host=w.clock.now(),
            tcp_pose=pose,
            joints=joints,
            tcp_speed=speed,
            tcp_force=force,
            safety_mode=safety,
            robot_mode=RobotMode.RUNNING,
            program_running=running,
            connected=True,
        )

    def _ik(self, tcp_pose: FloatArray) -> FloatArray:
        if self._joints is not None and np.array_equal(tcp_pose, self._ik_pose):
            return self._joints.copy()
        self._ik_pose = tcp_pose.copy()
        flange = pose_to_matrix(tcp_pose) @ self._T_tcp_flange
        q = kinematics.inverse_nearest(flange, self._joints)
        if q is None:
            if not self._ik_warned:
                self._ik_warned = True
                log.warning(
                    "sim arm TCP pose is out of the UR3's reach; joints hold their last value",
                    tcp_pose=np.round(tcp_pose, 4).tolist(),
                )
            return self._joints.copy() if self._joints is not None else np.zeros(6)
        self._ik_warned = False
        self._joints = q
        return q.copy()

    def servo(self, command: ServoCommand) -> int:
        self._require_link()
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            raise ProtectiveStopError(f"servo refused: {self.stop_reason}", device="arm")
        if not self.program_running:
            raise HalConnectionError(f"servo refused: {self.stop_reason or 'control script not running'}", device="arm")
        wps: list[Waypoint] = []
        for wp in command.waypoints:
            pose = np.asarray(wp.pose, dtype=np.float64).reshape(-1)
            if pose.shape != (6,) or not np.all(np.isfinite(pose)) or not math.isfinite(wp.t):
                raise HalConfigError(
                    f"servo waypoint must be a finite time and 6 finite numbers, got t={wp.t} pose={wp.pose!r}",
                    device="arm",
                )
            wps.append(Waypoint(float(wp.t), pose))
        now = self.world.clock.now()
        with self._cmd_lock:
            return self.interp.schedule(wps, now)

    def stop(self) -> None:
        self._require_link()
        with self.world.lock:
            self._servo_stop()

    def clear_protective_stop(self) -> None:
        self._require_link()
        with self.world.lock:
            was = self.stop_reason
            self._hold(self.measured_tcp_pose())
            self.safety_mode = SafetyMode.NORMAL
            self.program_running = True
            self.stop_reason = ""
            self.last_kick = self.world.time
        log.info("sim arm protective stop cleared; interpolator re-seeded from the measured pose", was=was)

    def set_watchdog(self, min_frequency_hz: float) -> None:
        self._require_link()
        if not (math.isfinite(min_frequency_hz) and min_frequency_hz > 0):
            raise HalConfigError(f"watchdog frequency must be a positive number, got {min_frequency_hz}", device="arm")
        with self.world.lock:
            self.watchdog_period = 1.0 / min_frequency_hz
            self.last_kick = self.world.time

    def kick_watchdog(self) -> None:
        self._require_link()
        if self.program_running:
            self.last_kick = self.world.time


class SimArm(Arm):
    """UR3 on the simulated world (registry backend ``hw.sim.arm:SimArm``)."""

    def __init__(
        self, name: str, cfg: SimArmConfig, world: SimWorld, call_timeout_s: float = DEFAULT_CALL_TIMEOUT_S
    ) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.world = world
        self.call_timeout_s = call_timeout_s
        self._ctl = world.arm_ctl
        self._worker: DeviceWorker | None = None

    @classmethod
    def from_config(cls, name: str, cfg: SimArmConfig, ctx: BuildContext) -> Self:
        from hw.sim.world import world_from_context

        timeout = LOCKSTEP_CALL_TIMEOUT_S if ctx.lockstep else DEFAULT_CALL_TIMEOUT_S
        return cls(name, cfg, world_from_context(ctx), call_timeout_s=timeout)

    @property
    def limits(self) -> ArmLimits:
        return self._ctl.limits

    @property
    def controller(self) -> ArmController:
        return self._ctl

    def info(self) -> DeviceInfo:
        return DeviceInfo(
            kind="arm",
            backend="sim",
            model="UR3 (simulated)",
            serial="sim-arm",
            extra={"control_hz": f"{1.0 / self._ctl.period:.0f}"},
        )

    async def _open(self) -> None:
        self.world.acquire(self)
        self._worker = DeviceWorker(self.name, self.world.faults, inline=self.world.lockstep)

    async def _close(self) -> None:
        worker, self._worker = self._worker, None
        if worker is not None:
            await asyncio.to_thread(worker.close)
        await asyncio.to_thread(self.world.release, self)

    def _w(self) -> DeviceWorker:
        self._check_open()
        if self._worker is None:
            raise HalConnectionError("arm worker is not running", device=self.name)
        return self._worker

    async def read_state(self) -> ArmState:
        # The controller publishes its state; reading it is a copy under the world lock, as the
        # UR3 backend reads its shared-memory ring. An injected hang goes through the worker.
        worker = self._w()
        if worker.stuck or self.world.faults.hang_pending(self.name):
            return await worker.call(self._ctl.read_state, self.call_timeout_s, "read_state")
        return self._ctl.read_state()

    async def servo(self, command: Approved[ServoCommand]) -> None:
        servo = require_approved(command, ServoCommand, self.name)
        worker = self._w()
        await worker.call(lambda: self._ctl.servo(servo), self.call_timeout_s, "servo")

    async def stop(self) -> None:
        await self._w().call(self._ctl.stop, self.call_timeout_s, "stop")

    async def clear_protective_stop(self) -> None:
        await self._w().call(self._ctl.clear_protective_stop, self.call_timeout_s, "clear_protective_stop")

    async def set_watchdog(self, min_frequency_hz: float) -> None:
        await self._w().call(lambda: self._ctl.set_watchdog(min_frequency_hz), self.call_timeout_s, "set_watchdog")

    async def kick_watchdog(self) -> None:
        await self._w().call(self._ctl.kick_watchdog, self.call_timeout_s, "kick_watchdog")
