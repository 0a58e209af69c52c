"""Injectable clocks: monotonic wall time, or the simulator's virtual time in lockstep.

Runtime code only ever calls ``clock.now()`` and ``await clock.sleep_until(t)``, so the same
tasks run against the real robot and, faster than real time and deterministically, against
the simulator.

Lockstep works like a discrete-event scheduler. Tasks that take part register as
*participants*. When every live participant is parked in ``sleep_until``, virtual time jumps to
the earliest deadline: the bound ``advance`` callback (the sim world's ``step_until``) runs the
physics up to it, then the sleepers due at that time wake, in deadline order. A participant
that is busy (awaiting a device call in a worker thread, say) holds time still, so no tick can
be skipped by a slow computation; device calls are bounded by wall-clock timeouts, so a hung
device stalls virtual time for at most that bound.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import NamedTuple, Protocol


class Clock(Protocol):
    lockstep: bool

    def now(self) -> float: ...

    async def sleep_until(self, t: float, priority: float = 0.0) -> None: ...

    def participant(self, name: str) -> AbstractContextManager[None]: ...

    def hold(self) -> AbstractContextManager[None]: ...

    def background(self, until: float) -> AbstractContextManager[None]: ...


class RealClock:
    """``time.monotonic()``; sleeps end at the deadline (asyncio's loop clock is monotonic too)."""

    lockstep = False

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float, priority: float = 0.0) -> None:
        """``priority`` orders lockstep wake-ups at equal deadlines; real time ignores it."""
        delay = t - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)

    @contextmanager
    def participant(self, name: str) -> Iterator[None]:
        yield

    @contextmanager
    def hold(self) -> Iterator[None]:
        yield

    @contextmanager
    def background(self, until: float) -> Iterator[None]:
        yield


class _Sleeper(NamedTuple):
    """A task waiting in :meth:`LockstepClock.sleep_until`; tuples order the heap (``order``
    is unique, so futures are never compared)."""

    t: float
    priority: float
    order: int
    fut: asyncio.Future[None]
    participant: bool


class LockstepClock:
    """Virtual time advanced only when every participant waits."""

    lockstep = True

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._advance: Callable[[float], None] | None = None
        self._participants: dict[asyncio.Task[object] | None, str] = {}
        self._order = itertools.count()
        self._sleepers: list[_Sleeper] = []  # a heap: deadline, then priority, then order
        # participants doing work that may overlap virtual time, each with the latest time
        # that work may take: task -> until
        self._background: dict[asyncio.Task[object] | None, float] = {}

    def now(self) -> float:
        return self._now

    def bind(self, advance: Callable[[float], None]) -> None:
        """``advance(t)`` must bring the simulated world to time ``t`` before sleepers wake."""
        self._advance = advance

    @property
    def participants(self) -> list[str]:
        return list(self._participants.values())

    @contextmanager
    def participant(self, name: str) -> Iterator[None]:
        """Register the current asyncio task as taking part in lockstep."""
        task = asyncio.current_task()
        if task in self._participants:
            raise RuntimeError(f"task is already a lockstep participant as {self._participants[task]!r}")
        self._participants[task] = name
        try:
            yield
        finally:
            del self._participants[task]
            self._maybe_advance()

    @contextmanager
    def hold(self) -> Iterator[None]:
        """Keep time still while tasks are being started, so that each registers as a
        participant before the first one's sleep can move time forward."""
        with self.participant("startup"):
            yield

    @contextmanager
    def background(self, until: float) -> Iterator[None]:
        """Let virtual time run on, up to ``until``, while the current participant awaits work
        that does not depend on it (a camera frame rendering from a scene snapshot taken at the
        exposure time). Time never passes ``until`` before the work is done, and a task due at
        ``until`` itself wakes only after it, so the result is the same as if time had stood
        still; the physics just overlaps the work."""
        task = asyncio.current_task()
        if task not in self._participants:
            yield
            return
        self._background[task] = max(float(until), self._now)
        asyncio.get_running_loop().call_soon(self._maybe_advance)
        try:
            yield
        finally:
            del self._background[task]
            asyncio.get_running_loop().call_soon(self._maybe_advance)

    async def sleep_until(self, t: float, priority: float = 0.0) -> None:
        """Wake at virtual time ``t``; sleepers due at the same time wake in ``priority``
        order (lower first), then in the order they went to sleep."""
        if t <= self._now:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        is_participant = asyncio.current_task() in self._participants
        heapq.heappush(self._sleepers, _Sleeper(float(t), float(priority), next(self._order), fut, is_participant))
        try:
            # Decide after the tasks already queued on the loop (tasks created together with
            # this one) have run their first step and registered as participants.
            asyncio.get_running_loop().call_soon(self._maybe_advance)
            await fut
        finally:
            if not fut.done():  # cancelled while sleeping
                fut.cancel()
            self._purge_cancelled()

    def _purge_cancelled(self) -> None:
        if any(s.fut.cancelled() for s in self._sleepers):
            self._sleepers = [s for s in self._sleepers if not s.fut.cancelled()]
            heapq.heapify(self._sleepers)

    def _live_waiters(self) -> int:
        return sum(1 for s in self._sleepers if s.participant and not s.fut.done())

    def _maybe_advance(self) -> None:
        """If all participants sleep (or work in the background), jump to the earliest deadline
        — no further than the earliest background limit — and wake who is due."""
        busy = len(self._participants) - len(self._background)
        if not self._participants or self._live_waiters() < busy:
            return
        self._purge_cancelled()
        if not self._sleepers and not self._background:
            return
        limit = min(self._background.values()) if self._background else float("inf")
        t = min(self._sleepers[0].t if self._sleepers else float("inf"), limit)
        if t > self._now:
            if self._advance is not None:
                self._advance(t)
            self._now = t
        woke = False
        # A sleeper due at the background limit waits for that work: it may read its result.
        while self._sleepers and self._sleepers[0].t <= self._now and self._sleepers[0].t < limit:
            fut = heapq.heappop(self._sleepers).fut
            if not fut.done():
                fut.set_result(None)
                woke = True
        if woke:
            # If only non-participants woke and they finish without sleeping again, nobody
            # would re-check: look again once the woken tasks have run.
            asyncio.get_running_loop().call_soon(self._maybe_advance)
