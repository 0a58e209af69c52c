"""Robotiq 2F-85 / 2F-140 register map (Modbus RTU), shared by the backend and the emulator.

Robot output (commands), 3 holding registers from 0x03E8, written with FC16::

    byte 0  ACTION REQUEST  bit0 rACT (activate), bit3 rGTO (go to), bit4 rATR (auto-release)
    byte 1,2 reserved
    byte 3  rPR position request   0x00 open .. 0xFF closed
    byte 4  rSP speed              0x00 slowest .. 0xFF fastest
    byte 5  rFR force              0x00 weakest .. 0xFF strongest

Robot input (status), 3 registers from 0x07D0, read with FC03 (FC04 also answered)::

    byte 0  GRIPPER STATUS  bit0 gACT, bit3 gGTO, bits4-5 gSTA, bits6-7 gOBJ
    byte 1  reserved
    byte 2  FAULT STATUS    bits0-3 gFLT, bits4-7 kFLT
    byte 3  gPR echo of the position request
    byte 4  gPO position
    byte 5  gCU current, about 10 mA per unit

Each register holds two bytes, the lower-numbered byte in its high half.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

OUTPUT_BASE = 0x03E8
INPUT_BASE = 0x07D0
N_REGISTERS = 3
DEFAULT_SLAVE = 9


class Sta(enum.IntEnum):
    RESET = 0
    ACTIVATING = 1
    ACTIVE = 3


class Obj(enum.IntEnum):
    MOVING = 0  # fingers in motion toward the requested position
    CONTACT_OPENING = 1  # stopped by contact while opening
    CONTACT_CLOSING = 2  # stopped by contact while closing
    AT_REQUEST = 3  # at the requested position: no object detected, or object lost


FAULTS: dict[int, str] = {
    0x00: "no fault",
    0x05: "action delayed: activation must complete first",
    0x07: "the activation bit must be set before an action",
    0x08: "maximum operating temperature exceeded",
    0x09: "no communication during at least 1 second",
    0x0A: "under minimum operating voltage",
    0x0B: "automatic release in progress",
    0x0C: "internal processor fault",
    0x0D: "activation fault",
    0x0E: "overcurrent triggered",
    0x0F: "automatic release completed",
}
MINOR_FAULTS = frozenset({0x05, 0x07, 0x08, 0x09})  # the others (0x0A..0x0F) need a reset: rACT 0 then 1


def describe_fault(code: int) -> str:
    return FAULTS.get(code, f"unknown fault {code:#04x}")


@dataclass(frozen=True, slots=True)
class ModelSpec:
    stroke: float  # m, opening at position 0
    speed_range: tuple[float, float]  # m/s at rSP 0 and 255
    force_range: tuple[float, float]  # N at rFR 0 and 255


MODELS: dict[str, ModelSpec] = {
    "2f-85": ModelSpec(stroke=0.085, speed_range=(0.020, 0.150), force_range=(20.0, 235.0)),
    "2f-140": ModelSpec(stroke=0.140, speed_range=(0.030, 0.250), force_range=(10.0, 125.0)),
}


@dataclass(frozen=True, slots=True)
class Request:
    act: bool = False
    gto: bool = False
    atr: bool = False
    position: int = 0
    speed: int = 0
    force: int = 0

    def registers(self) -> list[int]:
        action = (1 if self.act else 0) | (8 if self.gto else 0) | (16 if self.atr else 0)
        return [action << 8, self.position & 0xFF, ((self.speed & 0xFF) << 8) | (self.force & 0xFF)]

    @staticmethod
    def from_registers(regs: list[int]) -> Request:
        action = regs[0] >> 8
        return Request(
            act=bool(action & 1),
            gto=bool(action & 8),
            atr=bool(action & 16),
            position=regs[1] & 0xFF,
            speed=regs[2] >> 8,
            force=regs[2] & 0xFF,
        )


@dataclass(frozen=True, slots=True)
class Status:
    act: bool
    gto: bool
    sta: int
    obj: int
    flt: int
    kflt: int
    position_request: int
    position: int
    current: int

    def registers(self) -> list[int]:
        b0 = (1 if self.act else 0) | (8 if self.gto else 0) | ((self.sta & 3) << 4) | ((self.obj & 3) << 6)
        b2 = (self.flt & 0x0F) | ((self.kflt & 0x0F) << 4)
        return [
            b0 << 8,
            (b2 << 8) | (self.position_request & 0xFF),
            ((self.position & 0xFF) << 8) | (self.current & 0xFF),
        ]

    @staticmethod
    def from_registers(regs: list[int]) -> Status:
        b0, b2 = regs[0] >> 8, regs[1] >> 8
        return Status(
            act=bool(b0 & 1),
            gto=bool(b0 & 8),
            sta=(b0 >> 4) & 3,
            obj=(b0 >> 6) & 3,
            flt=b2 & 0x0F,
            kflt=b2 >> 4,
            position_request=regs[1] & 0xFF,
            position=regs[2] >> 8,
            current=regs[2] & 0xFF,
        )


def to_byte(value: float, lo: float, hi: float) -> int:
    """Map ``value`` in [lo, hi] linearly onto 0..255 (clamped)."""
    frac = (value - lo) / (hi - lo)
    return max(0, min(255, round(255 * frac)))


def from_byte(b: int, lo: float, hi: float) -> float:
    return lo + (hi - lo) * (b / 255.0)


def position_for_width(width: float, stroke: float) -> int:
    """0 = fully open (``stroke``), 255 = closed."""
    return max(0, min(255, round(255 * (1.0 - width / stroke))))


def width_for_position(position: int, stroke: float) -> float:
    return stroke * (1.0 - position / 255.0)
