"""Fault injection for the simulated cell, and the worker thread every sim device call runs on.

Faults are injected at run time with :meth:`hw.sim.world.SimWorld.inject` or scheduled from
``hal.sim.faults`` (each armed ``at_s`` sim seconds after an episode reset):

* ``camera_stop`` (target: camera role, or "" for every camera): reads time out from now on;
* ``camera_freeze``: frames keep coming with new seq and timestamps but the same image;
* ``arm_disconnect``: ``connected`` turns False, ``t_controller`` stops, servo raises;
* ``arm_protective_stop``: a protective stop, exactly as a force trip makes one;
* ``gripper_timeout``: every gripper call raises HalTimeoutError after the call's timeout;
* ``device_hang`` (target: device name "arm", "gripper", "global", "wrist"; "" = "arm"): the
  next call to that device blocks its worker thread until the faults are cleared; the caller
  awaits it with a bounded timeout and gets HalTimeoutError, the event loop never blocks;
* ``physics_blowup``: every velocity is set far beyond MuJoCo's limit, so the next step
  diverges and MuJoCo resets the state, as a real numerical blow-up does (the world then
  latches a protective stop and the episode is reported invalid).

Every sim device owns one :class:`DeviceWorker`; a camera's worker also owns its GL context.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import queue
import threading
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import structlog

from hw.config import SimFaultConfig, SimFaultKind
from hw.errors import DeviceClosedError, HalConfigError, HalTimeoutError

log = structlog.get_logger(__name__)

T = TypeVar("T")

FAULT_KINDS: tuple[str, ...] = typing.get_args(SimFaultKind)  # one list: the config's Literal
DEVICE_NAMES = ("arm", "gripper", "global", "wrist")


@dataclass(frozen=True, slots=True)
class ActiveFault:
    kind: str
    target: str
    since: float  # sim time


class FaultBoard:
    """Which faults are active, which are scheduled, and the gate hung workers wait on."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: list[ActiveFault] = []
        self._scheduled: list[tuple[float, str, str]] = []
        self._pending_hangs: set[str] = set()
        self._release = threading.Event()
        self._release.set()
        self._closed = False

    # ------------------------------------------------------------------ schedule
    def schedule(self, faults: tuple[SimFaultConfig, ...], t0: float) -> None:
        with self._lock:
            self._scheduled = sorted((t0 + f.at_s, f.kind, f.target) for f in faults)

    def due(self, now: float) -> list[tuple[str, str]]:
        """Scheduled faults whose time has come (removed from the schedule)."""
        if not self._scheduled or self._scheduled[0][0] > now:
            return []
        with self._lock:
            out = [(k, t) for when, k, t in self._scheduled if when <= now]
            self._scheduled = [s for s in self._scheduled if s[0] > now]
        return out

    # ------------------------------------------------------------------ state
    @staticmethod
    def normalise(kind: str, target: str) -> tuple[str, str]:
        if kind not in FAULT_KINDS:
            raise HalConfigError(f"unknown fault kind {kind!r}; expected one of {list(FAULT_KINDS)}")
        if kind == "device_hang":
            target = target or "arm"
            if target not in DEVICE_NAMES:
                raise HalConfigError(f"device_hang target {target!r}; expected one of {list(DEVICE_NAMES)}")
        elif kind.startswith("camera_") and target not in ("", "global", "wrist"):
            raise HalConfigError(f"{kind} target {target!r}; expected 'global', 'wrist' or '' (every camera)")
        elif not kind.startswith("camera_"):
            target = ""
        return kind, target

    def activate(self, kind: str, target: str, now: float) -> None:
        kind, target = self.normalise(kind, target)
        with self._lock:
            self._active.append(ActiveFault(kind, target, now))
            if kind == "device_hang":
                self._pending_hangs.add(target)
                self._release.clear()
        log.warning("sim fault injected", kind=kind, target=target or "*", sim_time=round(now, 4))

    def clear(self) -> None:
        with self._lock:
            self._active.clear()
            self._pending_hangs.clear()
            self._release.set()

    def close(self) -> None:
        self._closed = True
        self.clear()

    @property
    def active(self) -> list[ActiveFault]:
        return list(self._active)

    def is_active(self, kind: SimFaultKind | str, target: str = "") -> bool:
        return any(f.kind == kind and (f.target in ("", target)) for f in self._active)

    # ------------------------------------------------------------------ hangs
    def hang_pending(self, device: str) -> bool:
        """Whether the next call to ``device`` will hang (without consuming the hang)."""
        return device in self._pending_hangs

    def take_hang(self, device: str) -> bool:
        if not self._pending_hangs:
            return False
        with self._lock:
            if device in self._pending_hangs:
                self._pending_hangs.discard(device)
                return True
        return False

    def wait_released(self, abandon: Callable[[], bool]) -> None:
        """Block (a hung device call) until the faults are cleared, the world closes, or
        ``abandon()`` turns true (the device is being closed)."""
        while not self._release.wait(0.05):
            if abandon():
                return


_STOP = object()


class DeviceWorker:
    """One dedicated thread that runs a device's calls in order.

    ``call`` submits a function and awaits it off the event loop with a timeout. A call whose
    caller has given up is cancelled before it starts, so a stale command queued behind a hung
    call never reaches the device. ``periodic`` (optional) runs between calls and returns how
    long the thread may sleep before it needs to run again (a camera's frame pump).
    """

    def __init__(
        self,
        name: str,
        faults: FaultBoard,
        *,
        on_start: Callable[[], None] | None = None,
        on_stop: Callable[[], None] | None = None,
        periodic: Callable[[], float] | None = None,
        inline: bool = False,
    ) -> None:
        self.name = name
        #: run :meth:`call` on the caller's thread when nothing is queued and no hang is armed
        #: (lockstep sim devices: their calls are computations, never blocking I/O)
        self.inline = inline
        self._outstanding = 0  # submitted calls not finished (or cancelled) yet
        self._count_lock = threading.Lock()
        self._faults = faults
        self._on_start = on_start
        self._on_stop = on_stop
        self._periodic = periodic
        self._queue: queue.Queue[Any] = queue.Queue()
        self._closed = False
        self.stuck = False  # a call is blocked in an injected hang
        self._ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._thread = threading.Thread(target=self._run, name=f"sim-{name}", daemon=True)
        self._thread.start()

    @property
    def thread(self) -> threading.Thread:
        return self._thread

    async def wait_ready(self, timeout: float) -> None:
        """Await the thread's start-up (``on_start``), re-raising its error."""
        try:
            async with asyncio.timeout(timeout):
                await asyncio.wrap_future(self._ready)
        except TimeoutError:
            raise HalTimeoutError(f"device worker did not start within {timeout:.3g} s", device=self.name) from None

    def _run(self) -> None:
        try:
            if self._on_start is not None:
                self._on_start()
        except BaseException as exc:  # reported to the opener through wait_ready
            self._ready.set_exception(exc)
            self._closed = True
            return
        self._ready.set_result(None)
        try:
            while True:
                wait: float | None = None
                if self._periodic is not None:
                    if self._faults.take_hang(self.name):
                        log.warning("sim device worker hung (injected)", device=self.name)
                        self._faults.wait_released(lambda: self._closed)
                    if self._closed:
                        break
                    wait = max(0.0, self._periodic())
                try:
                    item = self._queue.get(timeout=wait)
                except queue.Empty:
                    continue
                if item is _STOP:
                    break
                fut, fn = item
                if not fut.set_running_or_notify_cancel():
                    continue
                if self._faults.take_hang(self.name):
                    log.warning("sim device call hung (injected)", device=self.name)
                    self.stuck = True
                    self._faults.wait_released(lambda: self._closed)
                    self.stuck = False
                    if self._closed:
                        fut.set_exception(DeviceClosedError("device closed while a call was hung", device=self.name))
                        continue
                try:
                    fut.set_result(fn())
                except BaseException as exc:
                    fut.set_exception(exc)
        finally:
            self._drain()
            if self._on_stop is not None:
                try:
                    self._on_stop()
                except Exception:
                    log.exception("sim device worker cleanup failed", device=self.name)

    def _drain(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not _STOP:
                item[0].cancel()

    def submit(self, fn: Callable[[], T]) -> concurrent.futures.Future[T]:
        if self._closed:
            raise DeviceClosedError("device worker is closed", device=self.name)
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()
        with self._count_lock:
            self._outstanding += 1
        fut.add_done_callback(self._done)
        self._queue.put((fut, fn))
        return fut

    def _done(self, _: concurrent.futures.Future[Any]) -> None:
        with self._count_lock:
            self._outstanding -= 1

    async def call(self, fn: Callable[[], T], timeout: float, what: str) -> T:
        if self.inline and self._outstanding == 0 and not self._faults.hang_pending(self.name):
            # lockstep: a sim call is a short computation that cannot block; nothing is queued
            # ahead of it and no hang is armed, so the thread hop would only cost time
            if self._closed:
                raise DeviceClosedError("device worker is closed", device=self.name)
            return fn()
        fut = self.submit(fn)
        try:
            async with asyncio.timeout(timeout):
                return await asyncio.wrap_future(fut)
        except TimeoutError:
            fut.cancel()
            raise HalTimeoutError(
                f"{what} did not return within {timeout:.3g} s (device call hung or worker busy)", device=self.name
            ) from None

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread (releasing it first if an injected hang holds it) and join it."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        if threading.current_thread() is self._thread:
            return
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("sim device worker did not stop in time", device=self.name, timeout_s=timeout)
