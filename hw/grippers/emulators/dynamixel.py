"""A DYNAMIXEL X-series servo (Protocol 2.0) driving a gripper, for tests and tools.

Instructions: PING, READ, WRITE, REBOOT (others answer "instruction error"). The control table
follows the X-series layout (:mod:`hw.grippers.dxl_table`): EEPROM writes need torque off
(access error otherwise), read-only fields refuse writes, goal current above the current limit
and goal positions outside the position limits are "data limit" errors. Status packets carry the
alert bit while the hardware error status is non-zero.

Physics: with torque on, the position moves toward the goal at the profile velocity. An object
(``set_object(ticks)``) stops the fingers when they close onto it (closing is the direction of
``closing_sign``); the present current then rises to the goal current. A hardware error turns
torque off. REBOOT answers, goes silent for ``reboot_s``, then resets the RAM area.
"""

from __future__ import annotations

import math
from typing import Any

from hw.grippers import dxl_protocol as dxl
from hw.grippers.dxl_table import (
    EEPROM_END,
    RPM_PER_VELOCITY_UNIT,
    TABLE_SIZE,
    TICKS_PER_REV,
    Addr,
    OperatingMode,
    le,
    s,
    u,
)
from hw.grippers.emulators.serve import Emulator
from hw.grippers.framing import Scan

_READ_ONLY = {*range(0, 7), Addr.HARDWARE_ERROR_STATUS, *range(int(Addr.REALTIME_TICK), TABLE_SIZE)}
_VALID_MODES = {int(m) for m in OperatingMode}


def _ticks_per_s(velocity_units: float) -> float:
    return velocity_units * RPM_PER_VELOCITY_UNIT * TICKS_PER_REV / 60.0


class DynamixelEmulator(Emulator[dxl.Packet]):
    def __init__(
        self,
        baudrate: int = 57600,
        *,
        servo_id: int = 1,
        model_number: int = 1020,
        firmware: int = 52,
        current_limit: int = 1193,
        start_ticks: int = 1024,
        closing_sign: int = 1,
        reboot_s: float = 0.05,
        reply_delay_s: float | None = None,
        seed: int = 0,
    ) -> None:
        table = bytearray(TABLE_SIZE)
        table[Addr.MODEL_NUMBER : Addr.MODEL_NUMBER + 2] = le(model_number, 2)
        table[Addr.FIRMWARE_VERSION] = firmware
        table[Addr.ID] = servo_id
        table[Addr.BAUD_RATE] = 1
        table[Addr.RETURN_DELAY_TIME] = 250
        table[Addr.OPERATING_MODE] = OperatingMode.POSITION
        table[Addr.MOVING_THRESHOLD : Addr.MOVING_THRESHOLD + 4] = le(10, 4)
        table[Addr.TEMPERATURE_LIMIT] = 80
        table[Addr.CURRENT_LIMIT : Addr.CURRENT_LIMIT + 2] = le(current_limit, 2)
        table[Addr.VELOCITY_LIMIT : Addr.VELOCITY_LIMIT + 4] = le(445, 4)
        table[Addr.MAX_POSITION_LIMIT : Addr.MAX_POSITION_LIMIT + 4] = le(4095, 4)
        table[Addr.MIN_POSITION_LIMIT : Addr.MIN_POSITION_LIMIT + 4] = le(0, 4)
        table[Addr.SHUTDOWN] = 0x34
        delay = 2e-6 * table[Addr.RETURN_DELAY_TIME] if reply_delay_s is None else reply_delay_s
        super().__init__(baudrate, reply_delay_s=delay, seed=seed)
        self.table = table
        self._reset_ram()
        self.position = float(start_ticks)
        self.velocity = 0.0  # ticks/s
        self.current = 0.0  # units
        self.blocked = False
        self.object_ticks: int | None = None
        self.closing_sign = 1 if closing_sign >= 0 else -1
        self.reboot_s = reboot_s
        self.rebooting_until = 0.0
        self.reboots = 0
        self._t_last: float | None = None
        self.table[Addr.GOAL_POSITION : Addr.GOAL_POSITION + 4] = le(start_ticks, 4, signed=True)

    # ---------------------------------------------------------------- control
    def set_object(self, ticks: int | None) -> None:
        with self.lock:
            self.object_ticks = ticks

    def set_hardware_error(self, bits: int) -> None:
        with self.lock:
            self.table[Addr.HARDWARE_ERROR_STATUS] = bits & 0xFF
            if bits:
                self.table[Addr.TORQUE_ENABLE] = 0

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            t = self.table
            return {
                "position": self.position,
                "goal_position": s(bytes(t), Addr.GOAL_POSITION, 4),
                "goal_current": s(bytes(t), Addr.GOAL_CURRENT, 2),
                "profile_velocity": u(bytes(t), Addr.PROFILE_VELOCITY, 4),
                "current_limit": u(bytes(t), Addr.CURRENT_LIMIT, 2),
                "operating_mode": t[Addr.OPERATING_MODE],
                "torque_enable": t[Addr.TORQUE_ENABLE],
                "hardware_error": t[Addr.HARDWARE_ERROR_STATUS],
                "present_current": self.current,
                "blocked": self.blocked,
                "reboots": self.reboots,
                "requests": self.requests,
                "replies": self.replies,
            }

    # ---------------------------------------------------------------- model
    def _reset_ram(self) -> None:
        t = self.table
        for a in range(EEPROM_END, TABLE_SIZE):
            t[a] = 0
        t[Addr.STATUS_RETURN_LEVEL] = 2
        limit = u(bytes(t), Addr.CURRENT_LIMIT, 2)
        t[Addr.GOAL_CURRENT : Addr.GOAL_CURRENT + 2] = le(limit, 2, signed=True)

    def step(self, now: float) -> None:
        t = self.table
        dt = 0.0 if self._t_last is None else max(0.0, now - self._t_last)
        self._t_last = now
        raw = bytes(t)
        torque = t[Addr.TORQUE_ENABLE] == 1 and t[Addr.HARDWARE_ERROR_STATUS] == 0
        before = self.position
        self.blocked = False
        if torque and now >= self.rebooting_until:
            goal = float(s(raw, Addr.GOAL_POSITION, 4))
            prof = u(raw, Addr.PROFILE_VELOCITY, 4) or u(raw, Addr.VELOCITY_LIMIT, 4)
            step = _ticks_per_s(prof) * dt
            delta = max(-step, min(step, goal - self.position))
            target = self.position + delta
            obj = self.object_ticks
            closing = (goal - self.position) * self.closing_sign > 0
            ahead = obj is not None and closing and (obj - self.position) * self.closing_sign >= 0
            if obj is not None and ahead and (target - obj) * self.closing_sign >= 0:
                target = float(obj)
                self.blocked = abs(goal - obj) > 1.0
            self.position = target
            goal_current = abs(s(raw, Addr.GOAL_CURRENT, 2))
            direction = math.copysign(1.0, goal - self.position) if goal != self.position else 0.0
            if self.blocked:
                self.current = direction * goal_current
            elif abs(goal - self.position) > 0.5:
                self.current = direction * 0.1 * goal_current
            else:
                self.current = 0.0
        else:
            self.current = 0.0
        self.velocity = (self.position - before) / dt if dt > 0 else 0.0
        vel_units = round(self.velocity * 60.0 / (TICKS_PER_REV * RPM_PER_VELOCITY_UNIT))
        moving = 1 if abs(vel_units) > u(raw, Addr.MOVING_THRESHOLD, 4) else 0
        goal_now = s(raw, Addr.GOAL_POSITION, 4)
        t[Addr.REALTIME_TICK : Addr.REALTIME_TICK + 2] = le(int(now * 1000) % 32768, 2)
        t[Addr.MOVING] = moving
        t[Addr.MOVING_STATUS] = 1 if abs(goal_now - self.position) <= 1.0 else 0
        t[Addr.PRESENT_CURRENT : Addr.PRESENT_CURRENT + 2] = le(round(self.current), 2, signed=True)
        t[Addr.PRESENT_VELOCITY : Addr.PRESENT_VELOCITY + 4] = le(vel_units, 4, signed=True)
        t[Addr.PRESENT_POSITION : Addr.PRESENT_POSITION + 4] = le(round(self.position), 4, signed=True)
        t[Addr.PRESENT_INPUT_VOLTAGE : Addr.PRESENT_INPUT_VOLTAGE + 2] = le(120, 2)
        t[Addr.PRESENT_TEMPERATURE] = 35

    # ---------------------------------------------------------------- protocol
    def scan_request(self, buf: bytes | bytearray) -> Scan[dxl.Packet]:
        return dxl.scan(buf)

    def frame_length(self, frame: dxl.Packet) -> int:
        return len(dxl.encode(frame))

    def _status(self, error: int = 0, params: bytes = b"") -> bytes:
        if self.table[Addr.HARDWARE_ERROR_STATUS]:
            error |= dxl.ERROR_ALERT
        return dxl.encode(dxl.status(self.table[Addr.ID], error, params))

    def handle(self, frame: dxl.Packet, now: float) -> bytes | None:
        ident = self.table[Addr.ID]
        if frame.is_status or frame.ident not in (ident, dxl.BROADCAST_ID):
            return None
        if now < self.rebooting_until:
            return None
        reply = self._execute(frame, now)
        return None if frame.ident == dxl.BROADCAST_ID else reply

    def _execute(self, frame: dxl.Packet, now: float) -> bytes:
        inst, p = frame.instruction, frame.params
        if inst == dxl.Instruction.PING:
            t = self.table
            return self._status(0, bytes(t[0:2]) + bytes([t[Addr.FIRMWARE_VERSION]]))
        if inst == dxl.Instruction.READ:
            if len(p) != 4:
                return self._status(5)
            addr, length = u(p, 0, 2), u(p, 2, 2)
            if length == 0 or addr + length > TABLE_SIZE:
                return self._status(4)
            return self._status(0, bytes(self.table[addr : addr + length]))
        if inst == dxl.Instruction.WRITE:
            if len(p) < 3:
                return self._status(5)
            return self._status(self._write(u(p, 0, 2), p[2:]))
        if inst == dxl.Instruction.REBOOT:
            reply = self._status(0)
            self.rebooting_until = now + self.wire_time(len(reply)) + self.reboot_s
            self.reboots += 1
            self._reset_ram()  # RAM back to defaults; EEPROM (operating mode, limits) survives
            return reply
        return self._status(2)

    def _write(self, addr: int, data: bytes) -> int:
        end = addr + len(data)
        if end > TABLE_SIZE:
            return 4
        t = self.table
        torque_on = t[Addr.TORQUE_ENABLE] == 1
        for a in range(addr, end):
            if a in _READ_ONLY or (a < EEPROM_END and torque_on):
                return 7
        trial = bytearray(t)
        trial[addr:end] = data
        raw = bytes(trial)
        if trial[Addr.OPERATING_MODE] not in _VALID_MODES:
            return 4
        limit = u(raw, Addr.CURRENT_LIMIT, 2)
        if addr < Addr.GOAL_CURRENT + 2 and end > Addr.GOAL_CURRENT and abs(s(raw, Addr.GOAL_CURRENT, 2)) > limit:
            return 6
        if addr < Addr.GOAL_POSITION + 4 and end > Addr.GOAL_POSITION:
            goal = s(raw, Addr.GOAL_POSITION, 4)
            lo, hi = s(raw, Addr.MIN_POSITION_LIMIT, 4), s(raw, Addr.MAX_POSITION_LIMIT, 4)
            if trial[Addr.OPERATING_MODE] in (OperatingMode.POSITION, OperatingMode.CURRENT_BASED_POSITION) and not (
                lo <= goal <= hi
            ):
                return 6
        if t[Addr.HARDWARE_ERROR_STATUS] and trial[Addr.TORQUE_ENABLE]:
            trial[Addr.TORQUE_ENABLE] = 0  # torque stays off until a reboot clears the error
        t[:] = trial
        return 0
