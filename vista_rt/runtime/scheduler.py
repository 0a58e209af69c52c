"""Periodic tasks with absolute deadlines.

Deadlines are ``start + k * period``: lateness never accumulates into drift. A cycle that runs
past one or more following deadlines does not trigger a burst of catch-up cycles; those cycles
are skipped and counted, as ros2_control's controller manager does on overrun.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from typing import Protocol

import structlog

from vista_rt.runtime.clock import Clock

log = structlog.get_logger(__name__)


class SampleSink(Protocol):
    def add(self, seconds: float) -> None: ...


class PeriodicTask:
    def __init__(
        self,
        name: str,
        period: float,
        fn: Callable[[int], Awaitable[None]],
        clock: Clock,
        stats: SampleSink | None = None,
        phase: float = 0.0,
        priority: float = 0.0,
    ) -> None:
        """``priority`` orders tasks due at the same instant in lockstep (lower first)."""
        if not period > 0:
            raise ValueError(f"periodic task {name!r}: period must be > 0, got {period}")
        self.name = name
        self.period = float(period)
        self.fn = fn
        self.clock = clock
        self.stats = stats
        self.phase = float(phase)
        self.priority = float(priority)
        self.ticks = 0
        self.skipped = 0
        self.overruns = 0
        self._stopped = False
        self.start_time: float | None = None

    def stop(self) -> None:
        """Finish after the cycle in progress."""
        self._stopped = True

    @property
    def stopped(self) -> bool:
        return self._stopped

    async def run(self) -> None:
        with self.clock.participant(self.name):
            await self._loop()

    async def _loop(self) -> None:
        clock = self.clock
        start = clock.now() + self.phase
        self.start_time = start
        k = 0
        while not self._stopped:
            deadline = start + k * self.period
            await clock.sleep_until(deadline, self.priority)
            if self.stopped:
                break
            woke = clock.now()
            if self.stats is not None:
                self.stats.add(max(0.0, woke - deadline))
            await self.fn(self.ticks)
            self.ticks += 1
            done = clock.now()
            if done - woke > self.period:
                self.overruns += 1
            k += 1
            next_deadline = start + k * self.period
            if done > next_deadline:
                missed = math.ceil((done - next_deadline) / self.period)
                self.skipped += missed
                k += missed
                log.debug("periodic.skip", task=self.name, missed=missed, tick=self.ticks)
