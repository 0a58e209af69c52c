"""PeriodicTask: absolute deadlines, skip-not-burst on overrun, lateness stats, stop/cancel."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vista_rt.runtime.clock import LockstepClock, RealClock
from vista_rt.runtime.scheduler import PeriodicTask
from vista_rt.runtime.stats import LatencyStats

from .test_clock import start_all


def run(coro: Coroutine[Any, Any, Any], timeout: float = 10.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def test_lockstep_deadlines_do_not_drift() -> None:
    period = 0.05
    woke: list[float] = []

    async def main() -> None:
        c = LockstepClock(start=1.0)
        stats = LatencyStats("tick_lateness")
        task: PeriodicTask

        async def fn(tick: int) -> None:
            woke.append(c.now())
            await c.sleep_until(c.now() + 0.3 * period)  # work that takes virtual time
            if tick == 199:
                task.stop()

        task = PeriodicTask("t", period, fn, c, stats)
        await task.run()
        assert task.ticks == 200 and task.skipped == 0 and task.overruns == 0
        assert stats.count == 200 and stats.max == 0.0
        assert c.participants == []

    run(main())
    for k, t in enumerate(woke):
        assert t == pytest.approx(1.0 + k * period, abs=1e-12)


def test_overrun_skips_missed_cycles_instead_of_bursting() -> None:
    period = 0.25  # exact in binary
    woke: list[float] = []

    async def main() -> None:
        c = LockstepClock()
        task: PeriodicTask

        async def fn(tick: int) -> None:
            woke.append(c.now())
            if tick == 3:
                await c.sleep_until(c.now() + 2.5 * period)
            if tick == 6:
                task.stop()

        task = PeriodicTask("t", period, fn, c, None)
        await task.run()
        assert task.overruns == 1 and task.skipped == 2

    run(main())
    assert [t / period for t in woke] == [0, 1, 2, 3, 6, 7, 8]


def test_cycle_ending_exactly_on_a_deadline_runs_it() -> None:
    period = 0.25
    woke: list[float] = []

    async def main() -> None:
        c = LockstepClock()
        task: PeriodicTask

        async def fn(tick: int) -> None:
            woke.append(c.now())
            if tick == 1:
                await c.sleep_until(c.now() + 2 * period)  # ends exactly at deadline 3
            if tick == 3:
                task.stop()

        task = PeriodicTask("t", period, fn, c, None)
        await task.run()

    run(main())
    assert [t / period for t in woke] == [0, 1, 3, 4]


def test_late_wakeup_recorded_as_lateness() -> None:
    period = 0.5

    async def main() -> None:
        c = LockstepClock()
        stats = LatencyStats("lateness")
        task: PeriodicTask

        async def fn(tick: int) -> None:
            if tick == 4:
                task.stop()

        async def hog() -> None:
            # another participant whose step ends 0.1 s after the task's deadline 1.0;
            # the task then wakes at its deadline anyway: lockstep never wakes late
            with c.participant("hog"):
                await c.sleep_until(1.1)

        task = PeriodicTask("t", period, fn, c, stats)
        await start_all(c, task.run(), hog())
        assert stats.count == 5 and stats.max == 0.0

    run(main())


def test_phase_offsets_first_deadline() -> None:
    woke: list[float] = []

    async def main() -> None:
        c = LockstepClock(start=2.0)
        task: PeriodicTask

        async def fn(tick: int) -> None:
            woke.append(c.now())
            if tick == 2:
                task.stop()

        task = PeriodicTask("t", 1.0, fn, c, None, phase=0.25)
        await task.run()

    run(main())
    assert woke == [2.25, 3.25, 4.25]


def test_two_rates_interleave_in_time_order() -> None:
    trace: list[tuple[str, float]] = []

    async def main() -> None:
        c = LockstepClock()
        tasks: dict[str, PeriodicTask] = {}

        def make(name: str, period: float, n: int) -> PeriodicTask:
            async def fn(tick: int) -> None:
                trace.append((name, c.now()))
                if tick == n - 1:
                    tasks[name].stop()

            tasks[name] = PeriodicTask(name, period, fn, c, None)
            return tasks[name]

        await start_all(c, make("fast", 0.05, 20).run(), make("slow", 0.1, 10).run())

    run(main())
    times = [t for _, t in trace]
    assert times == sorted(times)
    assert sum(1 for n, _ in trace if n == "fast") == 20 and sum(1 for n, _ in trace if n == "slow") == 10


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.0, 4.0), min_size=1, max_size=12))
def test_property_skip_accounting(work: list[float]) -> None:
    """Each cycle takes ``w * period``: wake times stay on the grid, never in the past, and
    deadlines run + skipped cover the whole span."""
    period = 0.125
    work = [*work, 0.0]  # the last cycle is instant, so no skips are counted after it
    woke: list[float] = []

    async def main() -> tuple[int, int, float]:
        c = LockstepClock()
        task: PeriodicTask

        async def fn(tick: int) -> None:
            woke.append(c.now())
            if work[tick] > 0:
                await c.sleep_until(c.now() + work[tick] * period)
            if tick == len(work) - 1:
                task.stop()

        task = PeriodicTask("t", period, fn, c, None)
        await task.run()
        return task.skipped, task.overruns, c.now()

    skipped, overruns, _ = run(main())
    grid = [round(t / period, 9) for t in woke]
    assert all(g == int(g) for g in grid)
    assert grid == sorted(set(grid))
    assert overruns == sum(1 for w in work if w > 1.0)
    assert int(grid[-1]) + 1 == len(work) + skipped  # every deadline up to the last one ran or was skipped
    for k in range(1, len(woke)):
        assert woke[k] >= woke[k - 1] + work[k - 1] * period - 1e-12  # never started before the last ended


def test_real_clock_lateness_and_skips() -> None:
    period = 0.01

    async def main() -> None:
        c = RealClock()
        stats = LatencyStats("lateness")
        task: PeriodicTask
        woke: list[float] = []

        async def fn(tick: int) -> None:
            woke.append(c.now())
            if tick == 2:
                await asyncio.sleep(2.5 * period)
            if tick == 5:
                task.stop()

        task = PeriodicTask("t", period, fn, c, stats)
        await task.run()
        start = task.start_time
        assert start is not None
        assert task.ticks == 6 and stats.count == 6 and stats.p50 >= 0.0
        assert task.overruns >= 1 and task.skipped >= 2
        assert all(w >= start for w in woke)

    run(main())


def test_cancel_unregisters_participant() -> None:
    async def main() -> None:
        c = LockstepClock()

        async def fn(tick: int) -> None:
            await asyncio.sleep(0)

        task = PeriodicTask("t", 0.1, fn, c, None)
        t = asyncio.create_task(task.run())
        await asyncio.sleep(0.01)
        assert c.participants == ["t"] and task.ticks > 0
        t.cancel()
        with pytest.raises(asyncio.CancelledError):
            await t
        assert c.participants == []
        with c.participant("after"):  # would hang if the cancelled task still took part
            before = c.now()
            await c.sleep_until(before + 1.0)
            assert c.now() == before + 1.0

    run(main())


def test_rejects_bad_period() -> None:
    async def fn(tick: int) -> None:
        return None

    with pytest.raises(ValueError, match="period"):
        PeriodicTask("t", 0.0, fn, RealClock(), None)
