"""Helpers for the UR3 hardware-in-the-loop tests (real ur_rtde against the emulator)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hw import commands
from hw.commands import Approved
from hw.config import UR3ArmConfig
from hw.interfaces import ServoCommand
from hw.types import DeviceFault, FaultKind, Waypoint
from hw.ur3.arm import UR3Arm

HOST = "127.0.0.1"


def ur3_config(**overrides: Any) -> UR3ArmConfig:
    base: dict[str, Any] = {"backend": "ur3", "host": HOST, "connect_timeout_s": 8.0}
    base.update(overrides)
    return UR3ArmConfig(**base)


_SOURCE = commands.EpochSource()


def approved(waypoints: list[Waypoint]) -> Approved[ServoCommand]:
    """What the safety guard would hand the arm (tests only)."""
    cmd = ServoCommand(tuple(waypoints))
    return Approved(cmd, epoch=_SOURCE.epoch, source=_SOURCE, _key=commands.claim_guard_key())


def along_x(metres: float) -> np.ndarray:
    return np.array([metres, 0.0, 0.0, 0.0, 0.0, 0.0])


def ramp(start: np.ndarray, end: np.ndarray, t0: float, duration: float, n: int = 8) -> list[Waypoint]:
    return [Waypoint(t=t0 + duration * (i + 1) / n, pose=start + (end - start) * (i + 1) / n) for i in range(n)]


class FaultLog:
    def __init__(self) -> None:
        self.faults: list[tuple[float, DeviceFault]] = []

    def __call__(self, fault: DeviceFault) -> None:
        self.faults.append((time.monotonic(), fault))

    def kinds(self) -> list[FaultKind]:
        return [f.kind for _, f in self.faults]

    def first(self, kind: FaultKind) -> tuple[float, DeviceFault] | None:
        return next(((t, f) for t, f in self.faults if f.kind == kind), None)

    async def wait_for(self, kind: FaultKind, timeout: float) -> tuple[float, DeviceFault]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hit = self.first(kind)
            if hit is not None:
                return hit
            await asyncio.sleep(0.002)
        raise AssertionError(f"no {kind.value} fault within {timeout} s; got {self.kinds()}")


@dataclass
class Rig:
    arm: UR3Arm
    faults: FaultLog
    kicker: Kicker


@contextlib.asynccontextmanager
async def opened_arm(cfg: UR3ArmConfig | None = None, kick_hz: float = 50.0) -> AsyncIterator[Rig]:
    """An open arm whose watchdog is kicked like the runtime does, plus its fault log."""
    arm = UR3Arm("arm", cfg or ur3_config())
    faults = FaultLog()
    arm.subscribe_faults(faults)
    await arm.open()
    kicker = Kicker(arm, kick_hz)
    try:
        yield Rig(arm, faults, kicker)
    finally:
        kicker.stop()
        await arm.close()


class Kicker:
    def __init__(self, arm: UR3Arm, hz: float) -> None:
        self.arm = arm
        self.period = 1.0 / hz
        self.task: asyncio.Task[None] | None = asyncio.create_task(self._run())

    async def _run(self) -> None:
        while True:
            with contextlib.suppress(Exception):
                await self.arm.kick_watchdog()
            await asyncio.sleep(self.period)

    def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            self.task = None


class Ticker:
    """Proves the event loop was never blocked: the largest gap between 5 ms ticks."""

    def __init__(self, period: float = 0.005) -> None:
        self.period = period
        self.max_gap = 0.0
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Ticker:
        self._task = asyncio.create_task(self._run())
        await asyncio.sleep(0)
        return self

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.period)
            now = time.monotonic()
            self.max_gap = max(self.max_gap, now - last)
            last = now

    async def __aexit__(self, *exc: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


def wait_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


async def await_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
