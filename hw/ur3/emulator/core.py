"""The emulated UR controller without sockets: robot motion, safety, and the control script.

:class:`ControllerCore` is stepped once per controller cycle (125 Hz CB3, 500 Hz e-Series) by
the server's tick thread. Its input registers are written by RTDE data packages; once per
cycle the emulated control script reads ``input_int_register_<offset>`` like ur_rtde's
``rtde_control.script`` main loop does before each ``sync()``, and answers on
``output_int_register_<offset>`` (1 = ready for a command, 2 = done with a command).

Motion model: while servoing, the TCP tracks the ``servoL`` target through
:class:`hw.interp.RateLimiter` with the UR3's TCP limits; ``stopl``-style stops brake along
the current velocity at the requested deceleration. Lookahead time and gain are recorded but
do not shape the motion. A stop of any safety category halts the TCP at once.
"""

from __future__ import annotations

import re
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from hw.interp import RateLimiter
from hw.types import ArmLimits, FloatArray, RobotMode, SafetyMode
from hw.ur3 import constants as C
from hw.ur3.emulator import kinematics

_SAFETY_BITS: dict[SafetyMode, tuple[int, ...]] = {
    SafetyMode.NORMAL: (C.SafetyStatusBit.NORMAL_MODE,),
    SafetyMode.REDUCED: (C.SafetyStatusBit.REDUCED_MODE,),
    SafetyMode.PROTECTIVE_STOP: (C.SafetyStatusBit.PROTECTIVE_STOPPED, C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY),
    SafetyMode.RECOVERY: (C.SafetyStatusBit.RECOVERY_MODE, C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY),
    SafetyMode.SAFEGUARD_STOP: (C.SafetyStatusBit.SAFEGUARD_STOPPED, C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY),
    SafetyMode.SYSTEM_EMERGENCY_STOP: (
        C.SafetyStatusBit.SYSTEM_EMERGENCY_STOPPED,
        C.SafetyStatusBit.EMERGENCY_STOPPED,
        C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY,
    ),
    SafetyMode.ROBOT_EMERGENCY_STOP: (
        C.SafetyStatusBit.ROBOT_EMERGENCY_STOPPED,
        C.SafetyStatusBit.EMERGENCY_STOPPED,
        C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY,
    ),
    SafetyMode.VIOLATION: (C.SafetyStatusBit.VIOLATION, C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY),
    SafetyMode.FAULT: (C.SafetyStatusBit.FAULT, C.SafetyStatusBit.STOPPED_DUE_TO_SAFETY),
}

_STOP_COMMANDS = frozenset(
    {C.ScriptCommand.SERVO_STOP, C.ScriptCommand.SPEED_STOP, C.ScriptCommand.STOPL, C.ScriptCommand.STOPJ}
)
_OFFSET_RE = re.compile(r"reg_offset_int\s*=\s*(?:#[^\n]*\n\s*)?(\d+)")
_CONTROL_SCRIPT_MARK = "RTDE Control Script"

MAX_ARRIVALS = 200_000


@dataclass(frozen=True, slots=True)
class ControllerModel:
    """Which controller generation the emulator pretends to be."""

    polyscope: str = "3.15.7.106331"  # CB3; "5.11.1.108318" is an e-Series
    serial: str = "2018300001"
    model: str = "UR3"

    @property
    def version(self) -> tuple[int, int, int, int]:
        parts = [int(p) for p in self.polyscope.split(".")]
        if len(parts) != 4:
            raise ValueError(f"polyscope version must look like 3.15.7.106331, got {self.polyscope!r}")
        return parts[0], parts[1], parts[2], parts[3]

    @property
    def e_series(self) -> bool:
        return self.version[0] > C.CB3_MAJOR_VERSION

    @property
    def rate_hz(self) -> float:
        return C.E_SERIES_RATE_HZ if self.e_series else C.CB3_RATE_HZ


@dataclass
class Stats:
    """Emulator-side records that tests and the benchmark read through the side channel."""

    servo_arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=MAX_ARRIVALS))
    servo_arrivals_user: deque[float] = field(default_factory=lambda: deque(maxlen=MAX_ARRIVALS))
    commands: Counter[int] = field(default_factory=Counter)
    command_log: deque[tuple[float, int]] = field(default_factory=lambda: deque(maxlen=500))
    unsupported: Counter[int] = field(default_factory=Counter)
    watchdog_trips: int = 0
    program_starts: int = 0
    program_stops: list[tuple[float, str]] = field(default_factory=list)
    unlocks: int = 0
    pauses: int = 0
    text_messages: list[str] = field(default_factory=list)
    safety_change: dict[str, float] = field(default_factory=dict)
    max_speed: float = 0.0
    max_accel: float = 0.0
    first_servo_targets: list[list[float]] = field(default_factory=list)  # first servoL of each program run
    ticks: int = 0
    overruns: int = 0


class ControllerCore:
    """State of one emulated controller; every method is called with the server lock held."""

    def __init__(
        self,
        model: ControllerModel,
        limits: ArmLimits,
        home_pose: FloatArray,
        unlock_delay_s: float = 5.0,
    ) -> None:
        self.model = model
        self.rate_hz = model.rate_hz
        self.dt = 1.0 / self.rate_hz
        self.limits = limits
        self.unlock_delay_s = unlock_delay_s
        self.home_pose = np.asarray(home_pose, dtype=np.float64)
        self.int_in = np.zeros(48, dtype=np.int64)
        self.double_in = np.zeros(48)
        self.int_out = np.zeros(48, dtype=np.int64)
        self.double_out = np.zeros(48)
        self.external_ft = np.zeros(6)
        self.stats = Stats()
        self.reset()

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Power-on state: robot running (brakes released), safety normal, no program."""
        self.t_controller = 1000.0
        self.pose = self.home_pose.copy()
        self.vel = np.zeros(6)
        self.q = kinematics.solve(self.pose)
        self.qd = np.zeros(6)
        self.tcp_force = np.zeros(6)
        self.limiter = RateLimiter(self.limits, self.dt)
        self.limiter.reset(self.pose)
        self.safety_mode = SafetyMode.NORMAL
        self.robot_mode = RobotMode.RUNNING
        self.t_protective_stop = 0.0
        self.int_in[:] = 0
        self.double_in[:] = 0.0
        self.int_out[:] = 0
        self.double_out[:] = 0.0
        self._stop_program_state()
        self.last_watchdog_input = 0.0
        self.stats = Stats()

    def _stop_program_state(self) -> None:
        self.runtime_state = C.RuntimeState.STOPPED
        self.reg_offset = 0
        self.executing_cmd = False
        self.busy_cmd = 0  # a non-realtime command still executing (braking stopl)
        self.servoing = False
        self.servo_target = self.pose.copy()
        self.servo_params = (0.008, 0.1, 300.0)
        self.brake_decel: float | None = None
        self.watchdog_hz = 0.0
        self._first_servo_seen = False

    @property
    def program_running(self) -> bool:
        return self.runtime_state == C.RuntimeState.PLAYING

    # ------------------------------------------------------------------ programs (script port)
    def start_program(self, source: str, now: float) -> None:
        """A program arrived on the script port: it replaces whatever program runs."""
        if self.program_running:
            self.stop_program("replaced by a new program", now)
        if not self.motion_allowed:
            self.stats.text_messages.append("program not started: robot is not ready for motion")
            return
        if _CONTROL_SCRIPT_MARK not in source:
            self.stats.text_messages.append("program ignored: only ur_rtde's control script is emulated")
            return
        self._stop_program_state()
        m = _OFFSET_RE.search(source)
        self.reg_offset = int(m.group(1)) if m else 0
        self.runtime_state = C.RuntimeState.PLAYING
        self.int_out[self.reg_offset] = C.SCRIPT_READY  # reset_async_progress(); signal_ready()
        self.int_out[self.reg_offset + 2] = -1
        self.stats.program_starts += 1
        self._first_servo_seen = False

    def stop_program(self, reason: str, now: float) -> None:
        if not self.program_running:
            return
        moving = float(np.linalg.norm(self.vel[:3])) > 0 or float(np.linalg.norm(self.vel[3:])) > 0
        self._stop_program_state()
        if moving and self.motion_allowed:
            self.brake_decel = self.limits.max_tcp_accel
        self.stats.program_stops.append((now, reason))

    # ------------------------------------------------------------------ inputs (RTDE)
    def write_inputs(self, values: dict[str, Any], now: float, t_arrival: float, t_user: float) -> None:
        for name, v in values.items():
            if name.startswith("input_int_register_"):
                self.int_in[int(name.rsplit("_", 1)[1])] = int(v)
            elif name.startswith("input_double_register_"):
                self.double_in[int(name.rsplit("_", 1)[1])] = float(v)
            elif name == "external_force_torque":
                self.external_ft[:] = np.asarray(v, dtype=np.float64)
        key = f"input_int_register_{self.reg_offset}"
        if key in values:
            self.last_watchdog_input = max(self.last_watchdog_input, t_arrival)
            if int(values[key]) == C.ScriptCommand.SERVOL:
                self.stats.servo_arrivals.append(t_arrival)
                self.stats.servo_arrivals_user.append(t_user)

    # ------------------------------------------------------------------ safety (side channel, dashboard)
    @property
    def motion_allowed(self) -> bool:
        return self.safety_mode.allows_motion and self.robot_mode == RobotMode.RUNNING

    def set_safety_mode(self, mode: SafetyMode, now: float) -> None:
        if mode == self.safety_mode:
            return
        self.safety_mode = mode
        self.stats.safety_change = {"mode": float(mode), "t_inject": now}
        if mode == SafetyMode.PROTECTIVE_STOP:
            self.t_protective_stop = now
        if not mode.allows_motion:
            self.halt()
            self.stop_program(f"safety mode {mode.name}", now)

    def halt(self) -> None:
        self.vel[:] = 0.0
        self.qd[:] = 0.0
        self.brake_decel = None
        self.limiter.reset(self.pose)

    def unlock_protective_stop(self, now: float) -> str:
        if self.safety_mode != SafetyMode.PROTECTIVE_STOP:
            return "Robot is not in protective stop"
        if now - self.t_protective_stop < self.unlock_delay_s:
            return (
                f"Cannot unlock protective stop until {self.unlock_delay_s:g}s after occurrence. "
                "Always inspect cause of protective stop before unlocking"
            )
        self.set_safety_mode(SafetyMode.NORMAL, now)
        self.stats.unlocks += 1
        return "Protective stop releasing"

    def set_robot_mode(self, mode: RobotMode, now: float) -> None:
        self.robot_mode = mode
        if mode != RobotMode.RUNNING:
            self.halt()
            self.stop_program(f"robot mode {mode.name}", now)

    # ------------------------------------------------------------------ the control cycle
    def tick(self, now: float, input_pending: bool = False) -> None:
        """One controller cycle: script step, watchdog, motion, then the new outputs.

        ``input_pending``: RTDE bytes have arrived that the readers have not parsed yet; the
        watchdog then waits for them instead of tripping (it judges arrivals, not our readers).
        """
        self.stats.ticks += 1
        self.t_controller += self.dt
        if self.program_running:
            self._script_step(now)
        if (
            self.program_running
            and self.watchdog_hz > 0
            and not input_pending
            and now - self.last_watchdog_input > 1.0 / self.watchdog_hz
        ):
            self.stats.watchdog_trips += 1
            self.stop_program("RTDE watchdog: input_int_register not updated in time", now)
        self._move()

    def _script_step(self, now: float) -> None:
        off = self.reg_offset
        cmd = int(self.int_in[off])
        if self.busy_cmd:
            if self.brake_decel is None:  # stopl finished: signal_done_with_cmd()
                self.int_out[off] = C.SCRIPT_DONE
                self.busy_cmd = 0
            return
        if cmd in C.REALTIME_COMMANDS:
            self._process(cmd, now)
            self.int_out[off] = C.SCRIPT_READY
        elif cmd == C.ScriptCommand.NO_CMD:
            self.executing_cmd = False
            self.int_out[off] = C.SCRIPT_READY
        elif not self.executing_cmd:
            self.executing_cmd = True
            keep_running = self._process(cmd, now)
            if not keep_running:
                self.stop_program("stopScript", now)
            elif not self.busy_cmd:
                self.int_out[off] = C.SCRIPT_DONE

    def _process(self, cmd: int, now: float) -> bool:
        """process_cmd(): returns False for stop script."""
        off = self.reg_offset
        d = self.double_in[off : off + 24]
        self.stats.commands[cmd] += 1
        self.stats.command_log.append((now, cmd))
        if cmd == C.ScriptCommand.SERVOL:
            target = d[0:6].copy()
            if not kinematics.reachable(target):
                self.stats.text_messages.append(f"servoL: get_inverse_kin failed for {target.tolist()}")
                self.stop_program("servoL target out of reach (inverse kinematics failed)", now)
                return True
            self.servo_target = target
            self.servo_params = (float(d[8]), float(d[9]), float(d[10]))
            self.servoing = True
            self.brake_decel = None
            if not self._first_servo_seen:
                self._first_servo_seen = True
                self.stats.first_servo_targets.append(target.tolist())
        elif cmd == C.ScriptCommand.SERVOJ:
            self.servo_target = kinematics.forward(d[0:6])
            self.servo_params = (float(d[8]), float(d[9]), float(d[10]))
            self.servoing = True
            self.brake_decel = None
        elif cmd in _STOP_COMMANDS:
            self.servoing = False
            self._start_brake(float(d[0]))
        elif cmd == C.ScriptCommand.SET_WATCHDOG:
            self.watchdog_hz = float(d[0])
            self.last_watchdog_input = now
        elif cmd == C.ScriptCommand.PROTECTIVE_STOP:
            self.set_safety_mode(SafetyMode.PROTECTIVE_STOP, now)
        elif cmd == C.ScriptCommand.STOP_SCRIPT:
            return False
        elif cmd in (C.ScriptCommand.SET_TCP, C.ScriptCommand.SET_PAYLOAD):
            pass  # accepted; the emulator models the TCP as the flange
        else:
            self.stats.unsupported[cmd] += 1
        return True

    def _start_brake(self, decel: float) -> None:
        decel = decel if decel > 0 else self.limits.max_tcp_accel
        if float(np.linalg.norm(self.vel)) < 1e-9:
            self.halt()
            return
        self.brake_decel = decel
        self.busy_cmd = C.ScriptCommand.STOPL

    def _move(self) -> None:
        if not self.motion_allowed:
            return
        dt = self.dt
        prev = self.pose
        v_prev = self.vel[:3].copy()
        if self.servoing and self.program_running:
            self.pose = self.limiter.step(self.servo_target)
            self.vel = self.limiter.velocity
        elif self.brake_decel is not None:
            self._brake_step(self.brake_decel, dt)
        if self.pose is not prev or np.any(self.vel):
            q_new = kinematics.ik_step(self.q, self.pose, iterations=1)
            self.qd = (q_new - self.q) / dt
            self.q = q_new
        speed = float(np.linalg.norm(self.vel[:3]))
        self.stats.max_speed = max(self.stats.max_speed, speed)
        self.stats.max_accel = max(self.stats.max_accel, float(np.linalg.norm(self.vel[:3] - v_prev)) / dt)

    def _brake_step(self, decel: float, dt: float) -> None:
        ang_decel = decel * self.limits.max_tcp_angular_accel / self.limits.max_tcp_accel
        v, w = self.vel[:3], self.vel[3:]
        sv, sw = float(np.linalg.norm(v)), float(np.linalg.norm(w))
        v_new = v * max(0.0, sv - decel * dt) / sv if sv > 0 else v
        w_new = w * max(0.0, sw - ang_decel * dt) / sw if sw > 0 else w
        pose = self.pose.copy()
        pose[:3] += 0.5 * (v + v_new) * dt
        pose[3:] = (Rotation.from_rotvec(0.5 * (w + w_new) * dt) * Rotation.from_rotvec(pose[3:])).as_rotvec()
        self.pose = pose
        self.vel = np.concatenate([v_new, w_new])
        if not np.any(self.vel):
            self.halt()

    # ------------------------------------------------------------------ outputs (RTDE)
    def outputs(self) -> dict[str, Any]:
        """Every RTDE output variable the emulator serves, for this cycle."""
        status = 0
        if self.robot_mode >= RobotMode.POWER_ON:
            status |= 1 << C.RobotStatusBit.POWER_ON
        if self.program_running:
            status |= 1 << C.RobotStatusBit.PROGRAM_RUNNING
        safety_bits = 0
        for bit in _SAFETY_BITS.get(self.safety_mode, ()):
            safety_bits |= 1 << bit
        pose = tuple(float(x) for x in self.pose)
        vel = tuple(float(x) for x in self.vel)
        q = tuple(float(x) for x in self.q)
        qd = tuple(float(x) for x in self.qd)
        zeros6 = (0.0,) * 6
        out: dict[str, Any] = {
            "timestamp": self.t_controller,
            "target_q": q,
            "target_qd": qd,
            "target_qdd": zeros6,
            "target_current": zeros6,
            "target_moment": zeros6,
            "actual_q": q,
            "actual_qd": qd,
            "actual_qdd": zeros6,
            "actual_current": zeros6,
            "actual_moment": zeros6,
            "joint_control_output": zeros6,
            "actual_TCP_pose": pose,
            "actual_TCP_speed": vel,
            "actual_TCP_force": tuple(float(x) for x in self.tcp_force),
            "target_TCP_pose": pose,
            "target_TCP_speed": vel,
            "actual_digital_input_bits": 0,
            "joint_temperatures": (30.0,) * 6,
            "actual_execution_time": 0.5,
            "robot_mode": int(self.robot_mode),
            "joint_mode": (253,) * 6,
            "safety_mode": int(self.safety_mode),
            "safety_status": int(self.safety_mode),
            "actual_tool_accelerometer": (0.0, 0.0, 9.81),
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "actual_momentum": 0.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "actual_robot_current": 0.5,
            "actual_joint_voltage": (48.0,) * 6,
            "actual_digital_output_bits": 0,
            "runtime_state": int(self.runtime_state),
            "elbow_position": (0.0, 0.0, 0.0),
            "elbow_velocity": (0.0, 0.0, 0.0),
            "robot_status_bits": status,
            "safety_status_bits": safety_bits,
            "analog_io_types": 0,
            "standard_analog_input0": 0.0,
            "standard_analog_input1": 0.0,
            "standard_analog_output0": 0.0,
            "standard_analog_output1": 0.0,
            "io_current": 0.0,
            "tool_mode": 0,
            "tool_analog_input_types": 0,
            "tool_analog_input0": 0.0,
            "tool_analog_input1": 0.0,
            "tool_output_voltage": 0,
            "tool_output_current": 0.0,
            "tool_temperature": 30.0,
            "tcp_force_scalar": float(np.linalg.norm(self.tcp_force[:3])),
            "ft_raw_wrench": tuple(float(x) for x in self.tcp_force),
            "payload": 0.0,
            "payload_cog": (0.0, 0.0, 0.0),
            "payload_inertia": zeros6,
            "output_bit_registers0_to_31": 0,
            "output_bit_registers32_to_63": 0,
        }
        for i in range(48):
            out[f"output_int_register_{i}"] = int(self.int_out[i])
            out[f"output_double_register_{i}"] = float(self.double_out[i])
        return out

    def snapshot(self) -> dict[str, Any]:
        s = self.stats
        return {
            "t": time.monotonic(),
            "t_controller": self.t_controller,
            "rate_hz": self.rate_hz,
            "pose": self.pose.tolist(),
            "velocity": self.vel.tolist(),
            "q": self.q.tolist(),
            "safety_mode": int(self.safety_mode),
            "robot_mode": int(self.robot_mode),
            "runtime_state": int(self.runtime_state),
            "program_running": self.program_running,
            "servoing": self.servoing,
            "servo_target": self.servo_target.tolist(),
            "servo_params": list(self.servo_params),
            "watchdog_hz": self.watchdog_hz,
            "watchdog_trips": s.watchdog_trips,
            "program_starts": s.program_starts,
            "program_stops": [list(x) for x in s.program_stops],
            "commands": {str(k): v for k, v in s.commands.items()},
            "command_log": [list(x) for x in s.command_log],
            "unsupported": {str(k): v for k, v in s.unsupported.items()},
            "unlocks": s.unlocks,
            "pauses": s.pauses,
            "text_messages": list(s.text_messages[-20:]),
            "safety_change": dict(s.safety_change),
            "max_speed": s.max_speed,
            "max_accel": s.max_accel,
            "first_servo_targets": [list(x) for x in s.first_servo_targets],
            "ticks": s.ticks,
            "overruns": s.overruns,
            "servo_count": len(s.servo_arrivals),
        }
