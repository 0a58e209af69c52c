"""Device contracts: Camera, Arm, Gripper.

Every method is a coroutine and must never block the event loop: a backend whose vendor
library can block (ur_rtde, pyrealsense2, a serial port) runs it on an owner thread or in an
owner process (:mod:`hw.isolation`) and bounds every call with a timeout, raising
:class:`hw.errors.HalTimeoutError`. A backend whose library can block *while holding the GIL*
(ur_rtde's constructor, ``rs.pipeline.start()``) must use process isolation.

Lifecycle follows anyio's resources: ``async with device:`` opens and closes it; ``close()`` is
idempotent and safe to call from ``finally`` blocks after a failed ``open()``.

Motion commands are :class:`hw.commands.Approved` values: only the safety guard makes them.
``stop()`` needs no approval: stopping is always allowed.
"""

from __future__ import annotations

import abc
import asyncio
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from hw.commands import Approved
from hw.errors import DeviceClosedError
from hw.types import (
    ArmLimits,
    ArmState,
    DeviceFault,
    DeviceInfo,
    Extrinsics,
    GripperCommand,
    GripperState,
    Intrinsics,
    RGBDFrame,
    Waypoint,
)


@dataclass(frozen=True, slots=True)
class ServoCommand:
    """Timestamped TCP waypoints for the arm's interpolator.

    Waypoints with ``t`` in the past are dropped by the backend; the remaining ones replace
    whatever the interpolator held after the first new waypoint's time.
    """

    waypoints: tuple[Waypoint, ...]


class Device(abc.ABC):
    """Common lifecycle: ``open`` once, ``close`` any number of times."""

    kind: str = "device"

    def __init__(self, name: str) -> None:
        self.name = name
        self._opened = False
        self._closed = False
        self._fault_listeners: list[Callable[[DeviceFault], None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None

    # ---------------------------------------------------------------- fault push
    def subscribe_faults(self, callback: Callable[[DeviceFault], None]) -> None:
        """Be told at once (on the event-loop thread) when the device detects a fault.

        The watchdog subscribes so that a protective stop seen by a backend's own cycle reaches
        it within that cycle instead of at its next poll.
        """
        self._fault_listeners.append(callback)

    def _bind_loop(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()

    def _emit_fault(self, fault: DeviceFault) -> None:
        """Backends call this from any thread; listeners run on the event-loop thread."""
        loop = self._loop
        for cb in list(self._fault_listeners):
            if loop is None or threading.get_ident() == self._loop_thread:
                cb(fault)
            elif not loop.is_closed():
                loop.call_soon_threadsafe(cb, fault)

    @property
    def is_open(self) -> bool:
        return self._opened and not self._closed

    async def open(self) -> None:
        if self._closed:
            raise DeviceClosedError("cannot reopen a closed device", device=self.name)
        if self._opened:
            return
        self._bind_loop()
        await self._open()
        self._opened = True

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        await self._close()

    async def __aenter__(self) -> Self:
        try:
            await self.open()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    def _check_open(self) -> None:
        if not self.is_open:
            raise DeviceClosedError("device is not open", device=self.name)

    @abc.abstractmethod
    async def _open(self) -> None: ...

    @abc.abstractmethod
    async def _close(self) -> None: ...

    @abc.abstractmethod
    def info(self) -> DeviceInfo: ...


class Camera(Device):
    """A depth-aligned RGB-D camera."""

    kind = "camera"

    @property
    @abc.abstractmethod
    def serial(self) -> str: ...

    @property
    @abc.abstractmethod
    def intrinsics(self) -> Intrinsics: ...

    @property
    @abc.abstractmethod
    def extrinsics(self) -> Extrinsics: ...

    @property
    @abc.abstractmethod
    def rate_hz(self) -> float: ...

    @property
    @abc.abstractmethod
    def dropped_frames(self) -> int:
        """Frames the device produced that never reached a reader (counted, not hidden)."""

    @abc.abstractmethod
    async def read(self, timeout: float) -> RGBDFrame:
        """Return the next frame newer than the last one returned.

        Raises :class:`hw.errors.HalTimeoutError` when none arrives within ``timeout`` seconds.
        """


class Arm(Device):
    """A TCP-servoed arm (UR3 contract)."""

    kind = "arm"

    @property
    @abc.abstractmethod
    def limits(self) -> ArmLimits: ...

    @abc.abstractmethod
    async def read_state(self) -> ArmState:
        """Latest measured state. Freshness is judged from ``t_controller``, not ``connected``."""

    @abc.abstractmethod
    async def servo(self, command: Approved[ServoCommand]) -> None:
        """Hand timestamped waypoints to the interpolator (non-blocking)."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Servo stop: decelerate to rest at the current pose and drop queued waypoints."""

    @abc.abstractmethod
    async def clear_protective_stop(self) -> None:
        """Operator action: unlock a protective stop and re-seed the interpolator from the
        measured pose, so that motion resumes from where the arm is (no jump to a stale target)."""

    @abc.abstractmethod
    async def set_watchdog(self, min_frequency_hz: float) -> None:
        """Enable the robot-side watchdog (ur_rtde ``setWatchdog``): the controller stops the
        arm when :meth:`kick_watchdog` is not called at least this often."""

    @abc.abstractmethod
    async def kick_watchdog(self) -> None: ...


class Gripper(Device):
    """A position-controlled parallel gripper with speed and force limits."""

    kind = "gripper"

    @property
    @abc.abstractmethod
    def width_range(self) -> tuple[float, float]: ...

    @property
    @abc.abstractmethod
    def max_speed(self) -> float: ...

    @property
    @abc.abstractmethod
    def max_force(self) -> float: ...

    @abc.abstractmethod
    async def read_state(self) -> GripperState: ...

    @abc.abstractmethod
    async def move(self, command: Approved[GripperCommand]) -> None:
        """Start moving to the commanded width (non-blocking); the width is clamped to
        :attr:`width_range` and speed/force to the device limits."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Hold the current width."""

    @abc.abstractmethod
    async def clear_fault(self) -> None: ...


@dataclass(slots=True)
class Hal:
    """The devices of one robot cell, as built from config by :func:`hw.registry.build_hal`."""

    arm: Arm
    gripper: Gripper
    cameras: dict[str, Camera]  # role ("global", "wrist") -> camera
    extras: dict[str, object]  # backend-shared objects, e.g. "sim_world"

    def devices(self) -> Sequence[Device]:
        return [self.arm, self.gripper, *self.cameras.values()]
