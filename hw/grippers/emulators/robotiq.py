"""A Robotiq 2F-85 / 2F-140 on Modbus RTU, for tests and tools.

Functions: FC03 (status at 0x07D0, or the command registers at 0x03E8), FC04 (status), FC06 and
FC16 (command registers); anything else is an "illegal function" exception, other addresses an
"illegal data address" exception. Requests to another slave get no reply.

Model: rACT 0 resets (clears faults); its rising edge activates (gSTA 1 for ``activation_s``,
then 3). With rGTO set the fingers move toward rPR at the speed chosen by rSP. An object
(``set_object(position)``) stops them while closing: gOBJ 2 and the current rises with rFR.
``set_fault(code)`` raises a gFLT code; a major one (0x0A..0x0F) stops motion until a reset.
"""

from __future__ import annotations

from typing import Any

from hw.grippers import modbus_rtu as mb
from hw.grippers import robotiq_map as rq
from hw.grippers.emulators.serve import Emulator
from hw.grippers.framing import Scan


class RobotiqEmulator(Emulator[mb.Frame]):
    def __init__(
        self,
        baudrate: int = 115200,
        *,
        slave_id: int = rq.DEFAULT_SLAVE,
        model: str = "2f-85",
        activation_s: float = 0.1,
        start_position: int = 0,
        reply_delay_s: float = 0.0005,
        seed: int = 0,
    ) -> None:
        if model not in rq.MODELS:
            raise ValueError(f"unknown Robotiq model {model!r}; expected one of {sorted(rq.MODELS)}")
        super().__init__(baudrate, reply_delay_s=reply_delay_s, seed=seed)
        self.slave_id = slave_id
        self.spec = rq.MODELS[model]
        self.activation_s = activation_s
        self.request = rq.Request()
        self.act = False
        self.sta = rq.Sta.RESET
        self.gto = False
        self.obj = rq.Obj.MOVING
        self.flt = 0
        self.position = float(start_position)
        self.current = 0
        self.object_position: int | None = None
        self.activations = 0
        self._activated_at = 0.0
        self._t_last: float | None = None

    # ---------------------------------------------------------------- control
    def set_object(self, position: int | None) -> None:
        with self.lock:
            self.object_position = position

    def set_fault(self, code: int) -> None:
        with self.lock:
            self.flt = code & 0x0F

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            return {
                "position": self.position,
                "request": self.request,
                "act": self.act,
                "sta": int(self.sta),
                "gto": self.gto,
                "obj": int(self.obj),
                "flt": self.flt,
                "current": self.current,
                "activations": self.activations,
                "requests": self.requests,
                "replies": self.replies,
            }

    # ---------------------------------------------------------------- model
    def _status(self) -> rq.Status:
        return rq.Status(
            act=self.act,
            gto=self.gto,
            sta=int(self.sta),
            obj=int(self.obj),
            flt=self.flt,
            kflt=0,
            position_request=self.request.position,
            position=round(self.position),
            current=self.current,
        )

    def _major(self) -> bool:
        return self.flt != 0 and self.flt not in rq.MINOR_FAULTS

    def step(self, now: float) -> None:
        dt = 0.0 if self._t_last is None else max(0.0, now - self._t_last)
        self._t_last = now
        if self.sta == rq.Sta.ACTIVATING and now - self._activated_at >= self.activation_s:
            self.sta = rq.Sta.ACTIVE
        if not (self.gto and self.sta == rq.Sta.ACTIVE) or self._major():
            self.current = 0
            return
        lo, hi = self.spec.speed_range
        units_per_s = rq.from_byte(self.request.speed, lo, hi) / self.spec.stroke * 255.0
        goal = float(self.request.position)
        step = units_per_s * dt
        delta = max(-step, min(step, goal - self.position))
        target = self.position + delta
        obj = self.object_position
        if obj is not None and goal > self.position and self.position <= obj <= target:
            self.position = float(obj)
            if goal > obj + 0.5:
                self.obj = rq.Obj.CONTACT_CLOSING
                self.current = min(255, 10 + self.request.force // 2)
                return
        else:
            self.position = target
        if abs(goal - self.position) < 0.5:
            self.obj = rq.Obj.AT_REQUEST
            self.current = 0
        else:
            self.obj = rq.Obj.MOVING
            self.current = 10

    def _apply(self, req: rq.Request, now: float) -> None:
        prev = self.request
        self.request = req
        if not req.act:
            self.act, self.sta, self.gto, self.obj, self.flt = False, rq.Sta.RESET, False, rq.Obj.MOVING, 0
            return
        if not prev.act or not self.act:
            self.act, self.sta, self._activated_at = True, rq.Sta.ACTIVATING, now
            self.activations += 1
        if req.gto:
            if self.sta != rq.Sta.ACTIVE:
                self.flt = 0x05
                return
            if self._major():
                return
            if self.flt in rq.MINOR_FAULTS:
                self.flt = 0
            self.gto = True
            if abs(req.position - self.position) >= 0.5:
                self.obj = rq.Obj.MOVING
        else:
            self.gto = False

    # ---------------------------------------------------------------- protocol
    def scan_request(self, buf: bytes | bytearray) -> Scan[mb.Frame]:
        return mb.scan_request(buf)

    def frame_length(self, frame: mb.Frame) -> int:
        return len(mb.encode(frame))

    def handle(self, frame: mb.Frame, now: float) -> bytes | None:
        if frame.slave not in (self.slave_id, 0):
            return None
        reply = self._execute(frame, now)
        return None if frame.slave == 0 else mb.encode(reply)

    def _execute(self, frame: mb.Frame, now: float) -> mb.Frame:
        fc, slave = frame.function, self.slave_id
        try:
            if fc in (mb.READ_HOLDING, mb.READ_INPUT):
                addr, count = mb.decode_address_count(frame)
                if not 1 <= count <= 125:
                    return mb.exception_response(slave, fc, 3)
                if addr >= rq.INPUT_BASE and addr + count <= rq.INPUT_BASE + rq.N_REGISTERS:
                    regs = self._status().registers()[addr - rq.INPUT_BASE : addr - rq.INPUT_BASE + count]
                    return mb.registers_response(slave, fc, regs)
                if fc == mb.READ_HOLDING and addr >= rq.OUTPUT_BASE and addr + count <= rq.OUTPUT_BASE + rq.N_REGISTERS:
                    regs = self.request.registers()[addr - rq.OUTPUT_BASE : addr - rq.OUTPUT_BASE + count]
                    return mb.registers_response(slave, fc, regs)
                return mb.exception_response(slave, fc, 2)
            if fc in (mb.WRITE_MULTIPLE, mb.WRITE_SINGLE):
                addr, count = mb.decode_address_count(frame)
                values = mb.decode_write_values(frame) if fc == mb.WRITE_MULTIPLE else [count]
                if fc == mb.WRITE_MULTIPLE and count != len(values):
                    return mb.exception_response(slave, fc, 3)
                if not (addr >= rq.OUTPUT_BASE and addr + len(values) <= rq.OUTPUT_BASE + rq.N_REGISTERS):
                    return mb.exception_response(slave, fc, 2)
                regs = self.request.registers()
                regs[addr - rq.OUTPUT_BASE : addr - rq.OUTPUT_BASE + len(values)] = values
                self._apply(rq.Request.from_registers(regs), now)
                if fc == mb.WRITE_SINGLE:
                    return mb.Frame(slave, fc, frame.data)
                return mb.Frame(slave, fc, frame.data[:4])
        except ValueError:
            return mb.exception_response(slave, fc, 3)
        return mb.exception_response(slave, fc, 1)
