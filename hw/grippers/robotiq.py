"""Robotiq 2F-85 / 2F-140 gripper over Modbus RTU (register map: :mod:`hw.grippers.robotiq_map`).

Open reads the status; unless the gripper is already activated (gSTA 3, no major fault) it runs
the activation sequence: rACT 0, rACT 1, then polls until gSTA reaches 3. Skipping activation
of an active gripper keeps a held object held across a service restart (activation strokes the
fingers). Width maps linearly onto position 0..255 (0 = open at the model's stroke); speed and
force map linearly onto 0..255 over the model's ranges, capped by ``max_speed``/``max_force``.
The poll reads the three status registers (FC03 at 0x07D0). gOBJ 1/2 is reported as contact
(force = the commanded force), gFLT as a :class:`hw.types.GripperFault`. ``stop()`` clears
rGTO; ``clear_fault()`` re-activates. Close only stops polling: the fingers stay as they are.

Frames are built by :mod:`hw.grippers.modbus_rtu` rather than by minimalmodbus, which reads a
fixed byte count and rejects the whole reply when garbage precedes it (no resynchronisation)
and does not retry. pymodbus was not adopted: the gripper needs two function codes, and one
owner-thread link shared with the Dynamixel backend keeps one set of timeout, retry and resync
rules. Tests check the emulator against minimalmodbus.
"""

from __future__ import annotations

import time

from hw.config import RobotiqGripperConfig
from hw.errors import DeviceFaultError, HalConfigError, HalTimeoutError, ProtocolError
from hw.grippers import modbus_rtu as mb
from hw.grippers import robotiq_map as rq
from hw.grippers.polled import PolledSerialGripper, poll_period_for
from hw.registry import BuildContext, Clock
from hw.types import DeviceInfo, GripperFault, GripperState

ACTIVATION_TIMEOUT_S = 5.0
REPLY_DELAY_S = 0.0005
_POLL_WIRE_BYTES = 8 + 5 + 2 * rq.N_REGISTERS

_FAULT_KINDS = {
    0x08: GripperFault.OVERHEAT,
    0x09: GripperFault.COMMUNICATION,
    0x0A: GripperFault.ELECTRICAL,
    0x0E: GripperFault.OVERLOAD,
}


def fault_for_code(code: int) -> GripperFault:
    if code == 0:
        return GripperFault.NONE
    return _FAULT_KINDS.get(code, GripperFault.OTHER)


def is_major(code: int) -> bool:
    return code != 0 and code not in rq.MINOR_FAULTS


class RobotiqGripper(PolledSerialGripper):
    backend = "robotiq"

    @classmethod
    def from_config(cls, name: str, cfg: RobotiqGripperConfig, ctx: BuildContext) -> RobotiqGripper:
        return cls(name, cfg, ctx.clock)

    def __init__(self, name: str, cfg: RobotiqGripperConfig, clock: Clock) -> None:
        spec = rq.MODELS[cfg.model]
        if cfg.width_max > spec.stroke + 1e-9:
            raise HalConfigError(
                f"width_max {cfg.width_max} m exceeds the {cfg.model} stroke of {spec.stroke} m", device=name
            )
        link_s = _POLL_WIRE_BYTES * 10 / cfg.baudrate + REPLY_DELAY_S
        super().__init__(
            name,
            port=cfg.port,
            baudrate=cfg.baudrate,
            timeout_s=cfg.timeout_s,
            retries=cfg.retries,
            clock=clock,
            width_range=(cfg.width_min, cfg.width_max),
            max_speed=min(cfg.max_speed, spec.speed_range[1]),
            max_force=min(cfg.max_force, spec.force_range[1]),
            poll_period_s=poll_period_for(link_s),
        )
        self.cfg = cfg
        self.spec = spec
        self._request = rq.Request()
        self._prev: tuple[float, float] | None = None  # (t_host, width) of the previous status
        self._raw: rq.Status | None = None

    def info(self) -> DeviceInfo:
        return DeviceInfo(
            kind="gripper",
            backend=self.backend,
            model=f"Robotiq {self.cfg.model.upper()}",
            serial=f"slave {self.cfg.slave_id}",
            extra={
                "port": self.cfg.port,
                "baudrate": str(self.cfg.baudrate),
                "poll_hz": f"{1.0 / self.link.poll_period_s:.0f}",
            },
        )

    # ------------------------------------------------------------------ transactions
    def _txn(self, request: mb.Frame, reply_len: int, what: str, retries: int | None = None) -> mb.Frame:
        slave = self.cfg.slave_id
        fc = request.function

        def match(f: mb.Frame) -> bool:
            if f.slave != slave:
                return False
            if f.is_exception:
                return f.function == fc | mb.EXCEPTION_BIT
            if fc in (mb.READ_HOLDING, mb.READ_INPUT):
                return f.function == fc and len(f.data) == reply_len - 4
            return f.function == fc and f.data[:4] == request.data[:4]

        reply = self.link.transact(
            mb.encode(request),
            lambda buf: mb.scan_response(buf, slave=slave, function=fc),
            match,
            what=what,
            reply_len=reply_len,
            retries=retries,
        )
        if reply.is_exception:
            raise DeviceFaultError(
                f"{what} refused by slave {slave}: Modbus exception {reply.exception_code} "
                f"({mb.describe_exception(reply.exception_code)})",
                device=self.name,
            )
        return reply

    def _read_raw_status(self, retries: int | None = None) -> rq.Status:
        req = mb.read_registers(self.cfg.slave_id, rq.INPUT_BASE, rq.N_REGISTERS)
        reply = self._txn(req, 5 + 2 * rq.N_REGISTERS, "status READ (FC03 0x07D0)", retries)
        try:
            return rq.Status.from_registers(mb.decode_registers(reply, rq.N_REGISTERS))
        except ValueError as exc:
            raise ProtocolError(f"status READ: {exc}", device=self.name) from exc

    def _send(self, request: rq.Request, what: str) -> None:
        frame = mb.write_registers(self.cfg.slave_id, rq.OUTPUT_BASE, request.registers())
        self._txn(frame, 8, f"WRITE {what} (FC16 0x03E8)")
        self._request = request

    # ------------------------------------------------------------------ device hooks (owner thread)
    def _device_open(self) -> None:
        status = self._read_raw_status()
        if status.act and status.sta == rq.Sta.ACTIVE and not is_major(status.flt):
            self._request = rq.Request(act=True, gto=False, position=status.position_request)
            return
        self._activate()

    def _activate(self) -> None:
        self._send(rq.Request(), "reset (rACT=0)")
        self._send(rq.Request(act=True), "activate (rACT=1)")
        deadline = time.monotonic() + ACTIVATION_TIMEOUT_S
        while True:
            status = self._read_raw_status()
            if is_major(status.flt):
                raise DeviceFaultError(
                    f"activation failed: fault {status.flt:#04x} ({rq.describe_fault(status.flt)})", device=self.name
                )
            if status.sta == rq.Sta.ACTIVE:
                return
            if time.monotonic() > deadline:
                raise HalTimeoutError(
                    f"activation did not complete within {ACTIVATION_TIMEOUT_S:.0f} s (gSTA={status.sta})",
                    device=self.name,
                )
            time.sleep(self.link.poll_period_s)

    def _read_status(self, retries: int | None) -> GripperState:
        st = self._read_raw_status(retries)
        self._raw = st
        t_host = self._clock.now() - self.link.wire_time(5 + 2 * rq.N_REGISTERS)
        width = rq.width_for_position(st.position, self.spec.stroke)
        speed = 0.0
        if self._prev is not None and t_host > self._prev[0]:
            speed = (width - self._prev[1]) / (t_host - self._prev[0])
        self._prev = (t_host, width)
        moving = st.gto and st.obj == rq.Obj.MOVING
        contact = st.obj in (rq.Obj.CONTACT_OPENING, rq.Obj.CONTACT_CLOSING)
        force = rq.from_byte(self._request.force, *self.spec.force_range) if contact else 0.0
        fault = fault_for_code(st.flt)
        detail = f"gFLT {st.flt:#04x}: {rq.describe_fault(st.flt)}" if st.flt else ""
        if fault == GripperFault.NONE and not (st.act and st.sta == rq.Sta.ACTIVE):
            fault, detail = GripperFault.OTHER, f"not activated (gACT={int(st.act)}, gSTA={st.sta})"
        return GripperState(
            t_host=t_host,
            t_device=t_host,  # the gripper has no clock of its own
            width=width,
            speed=speed if moving else 0.0,
            force=force,
            moving=moving,
            fault=fault,
            fault_detail=detail,
        )

    def _refuse_if_faulted(self) -> None:
        """Refuse motion on a major fault or when not activated; minor faults clear on the next command."""
        st = self._raw
        if st is None:
            return
        if is_major(st.flt):
            raise DeviceFaultError(
                f"gripper fault {st.flt:#04x} ({rq.describe_fault(st.flt)}); call clear_fault() to re-activate",
                device=self.name,
            )
        if not (st.act and st.sta == rq.Sta.ACTIVE):
            raise DeviceFaultError(
                f"gripper is not activated (gSTA={st.sta}); call clear_fault() to re-activate", device=self.name
            )

    def _device_move(self, width: float, speed: float, force: float) -> None:
        spec = self.spec
        request = rq.Request(
            act=True,
            gto=True,
            position=rq.position_for_width(width, spec.stroke),
            speed=rq.to_byte(speed, *spec.speed_range),
            force=rq.to_byte(force, *spec.force_range),
        )
        self._send(request, "move")

    def _transactions_per_move(self) -> int:
        return 1

    def _device_stop(self) -> None:
        r = self._request
        self._send(rq.Request(act=True, gto=False, position=r.position, speed=r.speed, force=r.force), "stop")

    def _device_clear_fault(self) -> None:
        self._activate()
        self._publish(self._read_status(None))

    def _clear_budget_s(self) -> float:
        return self._job_budget(8) + ACTIVATION_TIMEOUT_S + 0.5

    def _open_budget_s(self) -> float:
        return self._clear_budget_s()
