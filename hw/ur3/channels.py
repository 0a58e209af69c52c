"""Shared-memory channels between the UR3 backend (event loop) and its driver process.

* ``state``: the driver writes one record per cycle (measured state, fault bits); the parent's
  ``read_state`` reads the latest without calling into the child.
* ``commands``: the parent writes servo waypoints and stop requests; the driver drains them at
  the start of each cycle. ``servo()`` and ``stop()`` therefore never wait for the child.
* ``kicks``: the parent stamps each ``kick_watchdog()``; the driver forwards kicks to the
  controller only while these stamps are fresh.

Faults travel separately, on a one-way pipe the parent watches with ``loop.add_reader`` so
that a fault reaches the watchdog as soon as the driver's cycle sees it.
"""

from __future__ import annotations

import enum
import os
import secrets
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

from hw.config import UR3ArmConfig
from hw.ring import FieldSpec, RingBuffer
from hw.types import FaultKind

MAX_WAYPOINTS = 32  # per command record; longer commands span several records

STATE_FIELDS: FieldSpec = {
    "t_controller": ((), np.float64),
    "tcp_pose": ((6,), np.float64),
    "joints": ((6,), np.float64),
    "tcp_speed": ((6,), np.float64),
    "tcp_force": ((6,), np.float64),
    "setpoint": ((6,), np.float64),
    "robot_mode": ((), np.int32),
    "safety_mode": ((), np.int32),
    "runtime_state": ((), np.int32),
    "program_running": ((), np.uint8),
    "connected": ((), np.uint8),
    "fresh": ((), np.uint8),
    "streaming": ((), np.uint8),
    "faults": ((), np.int32),
}
STATE_CAPACITY = 512

COMMAND_FIELDS: FieldSpec = {
    "kind": ((), np.int32),
    "n": ((), np.int32),
    "times": ((MAX_WAYPOINTS,), np.float64),
    "poses": ((MAX_WAYPOINTS, 6), np.float64),
}
COMMAND_CAPACITY = 64

KICK_FIELDS: FieldSpec = {"count": ((), np.int64)}
KICK_CAPACITY = 4


class CommandKind(enum.IntEnum):
    WAYPOINTS = 1
    STOP = 2


FAULT_BITS: dict[FaultKind, int] = {kind: 1 << i for i, kind in enumerate(FaultKind)}


def fault_mask(kinds: set[FaultKind]) -> int:
    out = 0
    for k in kinds:
        out |= FAULT_BITS[k]
    return out


@dataclass(frozen=True, slots=True)
class FaultRecord:
    """Sent by the driver on every fault edge (``active`` True when it appears)."""

    kind: str  # FaultKind value
    active: bool
    detail: str
    t: float  # time.monotonic() of detection in the driver process


@dataclass(frozen=True, slots=True)
class DriverSpec:
    """Everything the driver process needs; picklable for the spawn start method."""

    name: str
    cfg: UR3ArmConfig
    frequency_hz: float
    state_shm: str
    command_shm: str
    kick_shm: str
    faults: Connection


@dataclass
class Channels:
    """The three rings, created by the parent (owner) or attached by the driver."""

    state: RingBuffer
    commands: RingBuffer
    kicks: RingBuffer

    @staticmethod
    def create(name: str) -> Channels:
        tag = f"vista-{name}-{os.getpid()}-{secrets.token_hex(4)}"
        state = RingBuffer(STATE_FIELDS, STATE_CAPACITY, shm_name=f"{tag}-state", create=True)
        try:
            commands = RingBuffer(COMMAND_FIELDS, COMMAND_CAPACITY, shm_name=f"{tag}-cmd", create=True)
        except BaseException:
            state.close()
            raise
        try:
            kicks = RingBuffer(KICK_FIELDS, KICK_CAPACITY, shm_name=f"{tag}-kick", create=True)
        except BaseException:
            state.close()
            commands.close()
            raise
        return Channels(state, commands, kicks)

    @staticmethod
    def attach(spec: DriverSpec) -> Channels:
        return Channels(
            RingBuffer(STATE_FIELDS, STATE_CAPACITY, shm_name=spec.state_shm, create=False),
            RingBuffer(COMMAND_FIELDS, COMMAND_CAPACITY, shm_name=spec.command_shm, create=False),
            RingBuffer(KICK_FIELDS, KICK_CAPACITY, shm_name=spec.kick_shm, create=False),
        )

    @property
    def names(self) -> tuple[str, str, str]:
        return (self.state.shm_name or "", self.commands.shm_name or "", self.kicks.shm_name or "")

    def close(self) -> None:
        self.state.close()
        self.commands.close()
        self.kicks.close()
