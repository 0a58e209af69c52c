"""DYNAMIXEL X-series control table (Protocol 2.0 firmware): addresses, sizes, units, bits.

Shared by the backend and the emulator. Addresses below 64 are EEPROM: the servo accepts
writes there only while torque is off.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Addr(enum.IntEnum):
    MODEL_NUMBER = 0  # 2
    FIRMWARE_VERSION = 6  # 1
    ID = 7  # 1
    BAUD_RATE = 8  # 1
    RETURN_DELAY_TIME = 9  # 1, units of 2 us
    DRIVE_MODE = 10  # 1
    OPERATING_MODE = 11  # 1
    MOVING_THRESHOLD = 24  # 4
    TEMPERATURE_LIMIT = 31  # 1
    CURRENT_LIMIT = 38  # 2
    VELOCITY_LIMIT = 44  # 4
    MAX_POSITION_LIMIT = 48  # 4
    MIN_POSITION_LIMIT = 52  # 4
    SHUTDOWN = 63  # 1
    TORQUE_ENABLE = 64  # 1
    LED = 65  # 1
    STATUS_RETURN_LEVEL = 68  # 1
    HARDWARE_ERROR_STATUS = 70  # 1
    GOAL_PWM = 100  # 2
    GOAL_CURRENT = 102  # 2, signed
    GOAL_VELOCITY = 104  # 4, signed
    PROFILE_ACCELERATION = 108  # 4
    PROFILE_VELOCITY = 112  # 4
    GOAL_POSITION = 116  # 4, signed
    REALTIME_TICK = 120  # 2, ms modulo 32768
    MOVING = 122  # 1
    MOVING_STATUS = 123  # 1
    PRESENT_PWM = 124  # 2
    PRESENT_CURRENT = 126  # 2, signed
    PRESENT_VELOCITY = 128  # 4, signed
    PRESENT_POSITION = 132  # 4, signed
    PRESENT_INPUT_VOLTAGE = 144  # 2, 0.1 V
    PRESENT_TEMPERATURE = 146  # 1, degC


EEPROM_END = 64
TABLE_SIZE = 147

# The status block the backend polls: realtime tick .. present position (16 bytes).
POLL_START = Addr.REALTIME_TICK
POLL_LENGTH = Addr.PRESENT_POSITION + 4 - Addr.REALTIME_TICK

# The command block written by one move(): goal current .. goal position (18 bytes).
COMMAND_START = Addr.GOAL_CURRENT
COMMAND_LENGTH = Addr.GOAL_POSITION + 4 - Addr.GOAL_CURRENT


class OperatingMode(enum.IntEnum):
    CURRENT = 0
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    CURRENT_BASED_POSITION = 5
    PWM = 16


class HardwareError(enum.IntFlag):
    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


def describe_hardware_error(bits: int) -> str:
    names = [f.name.lower().replace("_", " ") for f in HardwareError if bits & f and f.name]
    unknown = bits & ~sum(int(f) for f in HardwareError)
    if unknown:
        names.append(f"unknown bits {unknown:#04x}")
    return ", ".join(names) or "none"


TICKS_PER_REV = 4096
RPM_PER_VELOCITY_UNIT = 0.229


@dataclass(frozen=True, slots=True)
class ModelInfo:
    name: str
    current_unit_ma: float  # mA per unit of current limit / goal current / present current
    current_control: bool  # supports operating mode 5 (current-based position control)


# Model numbers as read at address 0 (ROBOTIS e-Manual).
MODELS: dict[int, ModelInfo] = {
    1000: ModelInfo("XH430-W210", 2.69, True),
    1010: ModelInfo("XH430-W350", 2.69, True),
    1020: ModelInfo("XM430-W350", 2.69, True),
    1030: ModelInfo("XM430-W210", 2.69, True),
    1060: ModelInfo("XL430-W250", 1.0, False),
    1120: ModelInfo("XM540-W270", 2.69, True),
    1130: ModelInfo("XM540-W150", 2.69, True),
    1190: ModelInfo("XL330-M077", 1.0, True),
    1200: ModelInfo("XL330-M288", 1.0, True),
}
DEFAULT_MODEL = ModelInfo("unknown X-series", 2.69, True)


def model_info(number: int) -> ModelInfo:
    return MODELS.get(number, DEFAULT_MODEL)


def u(data: bytes, offset: int, size: int) -> int:
    return int.from_bytes(data[offset : offset + size], "little", signed=False)


def s(data: bytes, offset: int, size: int) -> int:
    return int.from_bytes(data[offset : offset + size], "little", signed=True)


def le(value: int, size: int, *, signed: bool = False) -> bytes:
    return int(value).to_bytes(size, "little", signed=signed)
