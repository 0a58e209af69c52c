"""Gripper on one DYNAMIXEL X-series servo (Protocol 2.0), the usual UMI-style actuator.

Calibration is linear: ``ticks_at_width_min`` / ``ticks_at_width_max`` are the present-position
ticks with the fingers at ``width_min`` / ``width_max``. At open the servo is put in
current-based position control (operating mode 5) with ``current_limit_ma`` as its current
limit, told to hold where it is, and torque is enabled; close disables torque. A move writes one
contiguous block (goal current from force via ``newton_per_ma``, profile velocity from speed,
goal position from width). The status poll reads realtime tick .. present position in one READ;
when a status packet carries the alert bit the hardware error status (address 70) is read and
reported as a :class:`hw.types.GripperFault`. ``clear_fault()`` reboots the servo (instruction
0x08), waits for it to answer again and brings it back into service.

Frames are built and parsed by :mod:`hw.grippers.dxl_protocol` rather than ROBOTIS'
``dynamixel_sdk``: the SDK reads with a zero pyserial timeout in a busy loop (a core spinning
for every reply), derives its reply timeout from a fixed 16 ms latency-timer constant instead of
a configurable one, has no retries and gives up on the first bad CRC instead of resynchronising.
Tests check the emulator against the SDK and the CRC against its implementation.
"""

from __future__ import annotations

import time

from hw.config import DynamixelGripperConfig
from hw.errors import DeviceFaultError, HalConfigError, HalTimeoutError, ProtocolError
from hw.grippers import dxl_protocol as dxl
from hw.grippers.dxl_table import (
    COMMAND_START,
    POLL_LENGTH,
    POLL_START,
    RPM_PER_VELOCITY_UNIT,
    TICKS_PER_REV,
    Addr,
    HardwareError,
    ModelInfo,
    OperatingMode,
    describe_hardware_error,
    le,
    model_info,
    s,
    u,
)
from hw.grippers.polled import PolledSerialGripper, poll_period_for
from hw.registry import BuildContext, Clock
from hw.types import DeviceInfo, GripperFault, GripperState

RETURN_DELAY_S = 0.0005  # X-series default return delay time (250 x 2 us)
REBOOT_TIMEOUT_S = 2.0
_POLL_WIRE_BYTES = 14 + dxl.status_length(POLL_LENGTH)


# ----------------------------------------------------------------------------- calibration


def metres_per_tick(cfg: DynamixelGripperConfig) -> float:
    return (cfg.width_max - cfg.width_min) / (cfg.ticks_at_width_max - cfg.ticks_at_width_min)


def ticks_for_width(cfg: DynamixelGripperConfig, width: float) -> int:
    return round(cfg.ticks_at_width_min + (width - cfg.width_min) / metres_per_tick(cfg))


def width_for_ticks(cfg: DynamixelGripperConfig, ticks: float) -> float:
    return cfg.width_min + (ticks - cfg.ticks_at_width_min) * metres_per_tick(cfg)


def velocity_units_for_speed(cfg: DynamixelGripperConfig, speed: float) -> int:
    """Profile velocity (0.229 rpm units, >= 1: 0 would mean unlimited) for a finger speed in m/s."""
    rpm = speed / abs(metres_per_tick(cfg)) / TICKS_PER_REV * 60.0
    return max(1, round(rpm / RPM_PER_VELOCITY_UNIT))


def speed_for_velocity_units(cfg: DynamixelGripperConfig, units: int) -> float:
    """Signed finger speed (m/s, + opening) for a present velocity."""
    ticks_per_s = units * RPM_PER_VELOCITY_UNIT * TICKS_PER_REV / 60.0
    return ticks_per_s * metres_per_tick(cfg)


def fault_for_hardware_error(bits: int) -> GripperFault:
    if not bits:
        return GripperFault.NONE
    if bits & HardwareError.OVERLOAD:
        return GripperFault.OVERLOAD
    if bits & HardwareError.OVERHEATING:
        return GripperFault.OVERHEAT
    if bits & (HardwareError.ELECTRICAL_SHOCK | HardwareError.INPUT_VOLTAGE):
        return GripperFault.ELECTRICAL
    return GripperFault.OTHER


class DynamixelGripper(PolledSerialGripper):
    backend = "dynamixel"

    @classmethod
    def from_config(cls, name: str, cfg: DynamixelGripperConfig, ctx: BuildContext) -> DynamixelGripper:
        return cls(name, cfg, ctx.clock)

    def __init__(self, name: str, cfg: DynamixelGripperConfig, clock: Clock) -> None:
        if cfg.ticks_at_width_min == cfg.ticks_at_width_max:
            raise HalConfigError(
                f"ticks_at_width_min and ticks_at_width_max are both {cfg.ticks_at_width_min}: "
                "calibrate two different servo positions",
                device=name,
            )
        link_s = _POLL_WIRE_BYTES * 10 / cfg.baudrate + RETURN_DELAY_S
        super().__init__(
            name,
            port=cfg.port,
            baudrate=cfg.baudrate,
            timeout_s=cfg.timeout_s,
            retries=cfg.retries,
            clock=clock,
            width_range=(cfg.width_min, cfg.width_max),
            max_speed=cfg.max_speed,
            max_force=cfg.max_force,
            poll_period_s=poll_period_for(link_s),
        )
        self.cfg = cfg
        self._model: ModelInfo = model_info(0)
        self._model_number = 0
        self._firmware = 0
        self._limit_units = 1
        self._velocity_limit = 32767
        self._tick_last: int | None = None
        self._t_device_ms = 0

    def info(self) -> DeviceInfo:
        return DeviceInfo(
            kind="gripper",
            backend=self.backend,
            model=self._model.name if self._model_number else "not yet read",
            serial=f"id {self.cfg.servo_id}",
            firmware=str(self._firmware) if self._firmware else "",
            extra={
                "port": self.cfg.port,
                "baudrate": str(self.cfg.baudrate),
                "model_number": str(self._model_number),
                "poll_hz": f"{1.0 / self.link.poll_period_s:.0f}",
            },
        )

    # ------------------------------------------------------------------ transactions
    def _txn(self, packet: dxl.Packet, n_params: int, what: str, retries: int | None = None) -> dxl.Packet:
        ident = self.cfg.servo_id

        def match(p: dxl.Packet) -> bool:
            return p.is_status and p.ident == ident and (len(p.params) == n_params or p.error_number != 0)

        max_length = 2 * (n_params + 2) + 8
        reply = self.link.transact(
            dxl.encode(packet),
            lambda buf: dxl.scan(buf, max_length=max_length),
            match,
            what=what,
            reply_len=dxl.status_length(n_params),
            retries=retries,
        )
        if reply.error_number == 3:
            raise ProtocolError(f"{what}: servo {ident} received a corrupted packet (CRC error)", device=self.name)
        if reply.error_number:
            raise DeviceFaultError(
                f"{what} refused by servo {ident}: {dxl.describe_error(reply.error)}", device=self.name
            )
        return reply

    def _read(self, addr: Addr, size: int, retries: int | None = None) -> bytes:
        what = f"READ {addr.name.lower()} ({int(addr)}, {size} bytes)"
        return self._txn(dxl.read(self.cfg.servo_id, addr, size), size, what, retries).params

    def _write(self, addr: int, data: bytes, what: str) -> None:
        self._txn(dxl.write(self.cfg.servo_id, addr, data), 0, f"WRITE {what} ({addr})")

    # ------------------------------------------------------------------ device hooks (owner thread)
    def _device_open(self) -> None:
        cfg = self.cfg
        pong = self._txn(dxl.ping(cfg.servo_id), 3, f"PING id {cfg.servo_id} at {cfg.baudrate} baud")
        self._model_number = u(pong.params, 0, 2)
        self._firmware = pong.params[2]
        self._model = model_info(self._model_number)
        if not self._model.current_control:
            raise HalConfigError(
                f"{self._model.name} (model {self._model_number}) has no current-based position control "
                "(operating mode 5): use an X-series servo with current sensing",
                device=self.name,
            )
        self._limit_units = max(1, round(cfg.current_limit_ma / self._model.current_unit_ma))
        self._write(Addr.TORQUE_ENABLE, b"\x00", "torque off")
        self._write(Addr.OPERATING_MODE, bytes([OperatingMode.CURRENT_BASED_POSITION]), "operating mode 5")
        self._write(Addr.CURRENT_LIMIT, le(self._limit_units, 2), f"current limit {cfg.current_limit_ma:.0f} mA")
        self._velocity_limit = max(1, u(self._read(Addr.VELOCITY_LIMIT, 4), 0, 4))
        present = s(self._read(Addr.PRESENT_POSITION, 4), 0, 4)
        self._write_command(self._limit_units, velocity_units_for_speed(cfg, cfg.max_speed), present, "hold")
        self._write(Addr.TORQUE_ENABLE, b"\x01", "torque on")

    def _write_command(self, current_units: int, velocity_units: int, goal_ticks: int, what: str) -> None:
        velocity_units = min(velocity_units, self._velocity_limit)
        block = (
            le(current_units, 2, signed=True)
            + le(0, 4, signed=True)  # goal velocity: unused in mode 5
            + le(0, 4)  # profile acceleration: unlimited
            + le(velocity_units, 4)
            + le(goal_ticks, 4, signed=True)
        )
        self._write(COMMAND_START, block, f"{what} command block")

    def _read_status(self, retries: int | None) -> GripperState:
        cfg = self.cfg
        what = f"status READ ({int(POLL_START)}, {POLL_LENGTH} bytes)"
        reply = self._txn(dxl.read(cfg.servo_id, POLL_START, POLL_LENGTH), POLL_LENGTH, what, retries)
        t_host = self._clock.now() - self.link.wire_time(dxl.status_length(POLL_LENGTH))
        p = reply.params
        hw_bits = self._read(Addr.HARDWARE_ERROR_STATUS, 1, retries)[0] if reply.alert else 0
        tick = u(p, 0, 2)
        if self._tick_last is not None:
            self._t_device_ms += (tick - self._tick_last) % 32768
        self._tick_last = tick
        fault = fault_for_hardware_error(hw_bits)
        return GripperState(
            t_host=t_host,
            t_device=self._t_device_ms / 1000.0,
            width=width_for_ticks(cfg, s(p, 12, 4)),
            speed=speed_for_velocity_units(cfg, s(p, 8, 4)),
            force=abs(s(p, 6, 2)) * self._model.current_unit_ma * cfg.newton_per_ma,
            moving=bool(p[2]),
            fault=fault,
            fault_detail=f"hardware error status {hw_bits:#04x}: {describe_hardware_error(hw_bits)}" if hw_bits else "",
        )

    def _device_move(self, width: float, speed: float, force: float) -> None:
        cfg = self.cfg
        milliamps = force / cfg.newton_per_ma
        current = min(self._limit_units, max(1, round(milliamps / self._model.current_unit_ma)))
        self._write_command(current, velocity_units_for_speed(cfg, speed), ticks_for_width(cfg, width), "move")

    def _transactions_per_move(self) -> int:
        return 1

    def _device_stop(self) -> None:
        present = s(self._read(Addr.PRESENT_POSITION, 4), 0, 4)
        self._write(Addr.GOAL_POSITION, le(present, 4, signed=True), "goal position (stop)")

    def _device_clear_fault(self) -> None:
        self._txn(dxl.reboot(self.cfg.servo_id), 0, "REBOOT")
        deadline = time.monotonic() + REBOOT_TIMEOUT_S
        while True:
            try:
                self._txn(dxl.ping(self.cfg.servo_id), 3, "PING after REBOOT", retries=0)
                break
            except HalTimeoutError:
                if time.monotonic() > deadline:
                    raise HalTimeoutError(
                        f"servo {self.cfg.servo_id} did not answer within {REBOOT_TIMEOUT_S:.0f} s of REBOOT",
                        device=self.name,
                    ) from None
        self._device_open()
        self._publish(self._read_status(None))

    def _clear_budget_s(self) -> float:
        return self._job_budget(12) + REBOOT_TIMEOUT_S + self.link.timeout_s

    def _device_close(self) -> None:
        self._write(Addr.TORQUE_ENABLE, b"\x00", "torque off")
