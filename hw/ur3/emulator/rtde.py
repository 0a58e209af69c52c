"""RTDE wire format (protocol version 2) as the UR controller speaks it on TCP 30004.

A message is ``>H`` size (including the 3-byte header), one command byte, then the payload.
Commands: ``V`` request protocol version, ``v`` get URControl version, ``O`` setup outputs,
``I`` setup inputs, ``S`` start, ``P`` pause, ``U`` data package, ``M`` text message.
All numbers are big-endian.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

HEADER = struct.Struct(">HB")

CMD_REQUEST_PROTOCOL_VERSION = ord("V")
CMD_GET_URCONTROL_VERSION = ord("v")
CMD_TEXT_MESSAGE = ord("M")
CMD_DATA_PACKAGE = ord("U")
CMD_SETUP_OUTPUTS = ord("O")
CMD_SETUP_INPUTS = ord("I")
CMD_START = ord("S")
CMD_PAUSE = ord("P")

PROTOCOL_VERSION = 2

# RTDE type name -> struct format (without byte order) and number of scalars
TYPE_FORMATS: dict[str, tuple[str, int]] = {
    "BOOL": ("?", 1),
    "UINT8": ("B", 1),
    "UINT32": ("I", 1),
    "UINT64": ("Q", 1),
    "INT32": ("i", 1),
    "DOUBLE": ("d", 1),
    "VECTOR3D": ("3d", 3),
    "VECTOR6D": ("6d", 6),
    "VECTOR6INT32": ("6i", 6),
    "VECTOR6UINT32": ("6I", 6),
}


def _output_types() -> dict[str, str]:
    v6 = "VECTOR6D"
    names = {
        "timestamp": "DOUBLE",
        "target_q": v6,
        "target_qd": v6,
        "target_qdd": v6,
        "target_current": v6,
        "target_moment": v6,
        "actual_q": v6,
        "actual_qd": v6,
        "actual_qdd": v6,
        "actual_current": v6,
        "actual_moment": v6,
        "joint_control_output": v6,
        "actual_TCP_pose": v6,
        "actual_TCP_speed": v6,
        "actual_TCP_force": v6,
        "target_TCP_pose": v6,
        "target_TCP_speed": v6,
        "actual_digital_input_bits": "UINT64",
        "joint_temperatures": v6,
        "actual_execution_time": "DOUBLE",
        "robot_mode": "INT32",
        "joint_mode": "VECTOR6INT32",
        "safety_mode": "INT32",
        "safety_status": "INT32",
        "actual_tool_accelerometer": "VECTOR3D",
        "speed_scaling": "DOUBLE",
        "target_speed_fraction": "DOUBLE",
        "actual_momentum": "DOUBLE",
        "actual_main_voltage": "DOUBLE",
        "actual_robot_voltage": "DOUBLE",
        "actual_robot_current": "DOUBLE",
        "actual_joint_voltage": v6,
        "actual_digital_output_bits": "UINT64",
        "runtime_state": "UINT32",
        "elbow_position": "VECTOR3D",
        "elbow_velocity": "VECTOR3D",
        "robot_status_bits": "UINT32",
        "safety_status_bits": "UINT32",
        "analog_io_types": "UINT32",
        "standard_analog_input0": "DOUBLE",
        "standard_analog_input1": "DOUBLE",
        "standard_analog_output0": "DOUBLE",
        "standard_analog_output1": "DOUBLE",
        "io_current": "DOUBLE",
        "tool_mode": "UINT32",
        "tool_analog_input_types": "UINT32",
        "tool_analog_input0": "DOUBLE",
        "tool_analog_input1": "DOUBLE",
        "tool_output_voltage": "INT32",
        "tool_output_current": "DOUBLE",
        "tool_temperature": "DOUBLE",
        "tcp_force_scalar": "DOUBLE",
        "ft_raw_wrench": v6,
        "payload": "DOUBLE",
        "payload_cog": "VECTOR3D",
        "payload_inertia": v6,
        "output_bit_registers0_to_31": "UINT32",
        "output_bit_registers32_to_63": "UINT32",
    }
    for i in range(48):
        names[f"output_int_register_{i}"] = "INT32"
        names[f"output_double_register_{i}"] = "DOUBLE"
    return names


def _input_types() -> dict[str, str]:
    names = {
        "speed_slider_mask": "UINT32",
        "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8",
        "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8",
        "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8",
        "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8",
        "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE",
        "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": "VECTOR6D",
    }
    for i in range(48):
        names[f"input_int_register_{i}"] = "INT32"
        names[f"input_double_register_{i}"] = "DOUBLE"
    for i in range(64, 128):
        names[f"input_bit_register_{i}"] = "BOOL"
    return names


OUTPUT_TYPES = _output_types()
INPUT_TYPES = _input_types()


class ProtocolViolation(ValueError):
    """A client sent a message the controller cannot accept."""


def frame(command: int, payload: bytes = b"") -> bytes:
    size = HEADER.size + len(payload)
    if size > 0xFFFF:
        raise ProtocolViolation(f"RTDE message of {size} bytes exceeds the 65535-byte limit")
    return HEADER.pack(size, command) + payload


def text_message(message: str, source: str = "emulator", level: int = 1) -> bytes:
    """Controller -> client ``M`` message (protocol v2: length-prefixed message and source)."""
    msg = message.encode()[:255]
    src = source.encode()[:255]
    return frame(CMD_TEXT_MESSAGE, bytes([len(msg)]) + msg + bytes([len(src)]) + src + bytes([level]))


def split_names(payload: bytes) -> list[str]:
    return [n for n in payload.decode("ascii", errors="replace").strip().split(",") if n]


@dataclass(frozen=True, slots=True)
class Recipe:
    """One output or input recipe: variable names with their RTDE types."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    fmt: struct.Struct

    @staticmethod
    def build(recipe_id: int, names: Sequence[str], types: Sequence[str]) -> Recipe:
        codes = "".join(TYPE_FORMATS[t][0] for t in types)
        return Recipe(recipe_id, tuple(names), tuple(types), struct.Struct(">" + codes))

    def pack(self, values: dict[str, Any]) -> bytes:
        flat: list[Any] = []
        for name, typ in zip(self.names, self.types, strict=True):
            v = values[name]
            if TYPE_FORMATS[typ][1] == 1:
                flat.append(v)
            else:
                flat.extend(v)
        return frame(CMD_DATA_PACKAGE, bytes([self.recipe_id]) + self.fmt.pack(*flat))

    def unpack(self, body: bytes) -> dict[str, Any]:
        """Decode a data package body (after the recipe id byte)."""
        if len(body) < self.fmt.size:
            raise ProtocolViolation(
                f"data package for recipe {self.recipe_id} has {len(body)} bytes, expected {self.fmt.size}"
            )
        flat = list(self.fmt.unpack_from(body))
        out: dict[str, Any] = {}
        i = 0
        for name, typ in zip(self.names, self.types, strict=True):
            n = TYPE_FORMATS[typ][1]
            out[name] = flat[i] if n == 1 else tuple(flat[i : i + n])
            i += n
        return out


def lookup_types(names: Iterable[str], table: dict[str, str]) -> list[str]:
    return [table.get(n, "NOT_FOUND") for n in names]
