"""Clocks: monotonic real time and the lockstep virtual clock."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Coroutine
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vista_rt.runtime.clock import LockstepClock, RealClock


async def start_all(c: LockstepClock, *coros: Coroutine[Any, Any, Any]) -> list[Any]:
    """Start tasks while a "startup" participant holds time, so that every task has
    registered before the first jump (a participant registers when its task first runs)."""
    with c.participant("startup"):
        tasks = [asyncio.create_task(co) for co in coros]
        for _ in range(3):
            await asyncio.sleep(0)
    return list(await asyncio.gather(*tasks))


def run(coro: Coroutine[Any, Any, Any], timeout: float = 5.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


# --------------------------------------------------------------------------- real clock


def test_real_clock_is_monotonic_and_sleeps_until_deadline() -> None:
    async def main() -> None:
        c = RealClock()
        a = c.now()
        assert abs(a - time.monotonic()) < 0.05
        deadline = c.now() + 0.02
        await c.sleep_until(deadline)
        assert c.now() >= deadline
        before = c.now()
        await c.sleep_until(before - 1.0)  # in the past: returns at once
        assert c.now() - before < 0.05

    run(main())


# --------------------------------------------------------------------------- lockstep


def test_start_and_single_participant_jump() -> None:
    advanced: list[float] = []

    async def main() -> None:
        c = LockstepClock(start=5.0)
        c.bind(advanced.append)
        assert c.now() == 5.0
        with c.participant("a"):
            t0 = time.monotonic()
            await c.sleep_until(105.0)  # 100 virtual seconds, no real waiting
            assert c.now() == 105.0
            assert time.monotonic() - t0 < 1.0
            await c.sleep_until(100.0)  # the past: no jump back
            assert c.now() == 105.0

    run(main())
    assert advanced == [105.0]


def test_advance_runs_before_sleepers_wake() -> None:
    seen: list[tuple[str, float]] = []

    async def main() -> None:
        c = LockstepClock()
        c.bind(lambda t: seen.append(("advance", t)))
        with c.participant("a"):
            await c.sleep_until(0.5)
            seen.append(("woke", c.now()))

    run(main())
    assert seen == [("advance", 0.5), ("woke", 0.5)]


def test_sleepers_wake_in_deadline_order() -> None:
    order: list[tuple[str, float]] = []

    async def sleeper(c: LockstepClock, name: str, deadlines: list[float]) -> None:
        with c.participant(name):
            for d in deadlines:
                await c.sleep_until(d)
                order.append((name, c.now()))

    async def main() -> None:
        c = LockstepClock()
        await start_all(
            c,
            sleeper(c, "a", [0.3, 0.6]),
            sleeper(c, "b", [0.2, 0.4, 0.6]),
            sleeper(c, "c", [0.1, 0.5]),
        )

    run(main())
    times = [t for _, t in order]
    assert times == sorted(times)
    assert order[:4] == [("c", 0.1), ("b", 0.2), ("a", 0.3), ("b", 0.4)]
    assert {n for n, t in order if t == 0.6} == {"a", "b"}


def test_busy_participant_holds_time() -> None:
    async def main() -> None:
        c = LockstepClock()
        busy_done = asyncio.Event()
        now_while_busy: list[float] = []

        async def sleeper() -> None:
            with c.participant("sleeper"):
                await c.sleep_until(1.0)

        async def busy() -> None:
            with c.participant("busy"):
                await asyncio.sleep(0.05)  # real work, not a clock wait
                now_while_busy.append(c.now())
                busy_done.set()
                await c.sleep_until(2.0)

        await start_all(c, sleeper(), busy())
        assert now_while_busy == [0.0]
        assert c.now() == 2.0

    run(main())


def test_background_work_lets_time_run_up_to_its_limit_and_holds_the_reader_due_there() -> None:
    """A participant awaiting background work (a frame rendering) lets time run on to
    ``until``: a task due before then runs meanwhile, a task due at ``until`` (the frame's
    reader) wakes only after the work is done, and time never passes ``until`` before."""
    log: list[tuple[str, float]] = []

    async def main() -> None:
        c = LockstepClock()
        c.bind(lambda t: log.append(("advance", t)))
        release = asyncio.Event()

        async def camera() -> None:
            with c.participant("camera"):
                with c.background(until=0.03):
                    await release.wait()  # the render, done off the loop
                    log.append(("frame", c.now()))
                await c.sleep_until(1.0)

        async def early() -> None:
            with c.participant("early"):
                await c.sleep_until(0.01)
                log.append(("early", c.now()))
                await c.sleep_until(1.0)

        async def reader() -> None:
            with c.participant("reader"):
                await c.sleep_until(0.03)
                log.append(("reader", c.now()))
                await c.sleep_until(1.0)

        async def renderer() -> None:  # not a participant: the worker finishing the frame
            for _ in range(20):
                await asyncio.sleep(0)
            assert c.now() == 0.03  # time ran on to the limit, not past it
            release.set()

        await start_all(c, camera(), early(), reader(), renderer())

    run(main())
    names = [n for n, _ in log if n != "advance"]
    assert names.index("early") < names.index("frame") < names.index("reader")
    assert ("frame", 0.03) in log and ("reader", 0.03) in log
    assert [t for n, t in log if n == "advance"][:2] == [0.01, 0.03]


def test_sleepers_due_together_wake_in_priority_order() -> None:
    order: list[str] = []

    async def sleeper(c: LockstepClock, name: str, priority: float) -> None:
        with c.participant(name):
            await c.sleep_until(0.5, priority)
            order.append(name)

    async def main() -> None:
        c = LockstepClock()
        await start_all(c, sleeper(c, "late", 0.05), sleeper(c, "first", -1.0), sleeper(c, "plain", 0.0))

    run(main())
    assert order == ["first", "plain", "late"]


def test_non_participant_is_not_waited_for() -> None:
    async def main() -> None:
        c = LockstepClock()
        stall = asyncio.Event()

        async def outsider() -> None:
            await stall.wait()  # never set: would block time if it were waited for

        task = asyncio.create_task(outsider())
        with c.participant("p"):
            await c.sleep_until(3.0)
        assert c.now() == 3.0
        task.cancel()

    run(main())


def test_non_participant_sleeper_does_not_stall_participants() -> None:
    async def main() -> None:
        c = LockstepClock()

        async def outsider() -> None:
            await c.sleep_until(0.5)

        task = asyncio.create_task(outsider())
        await asyncio.sleep(0)
        with c.participant("p"):
            await c.sleep_until(1.0)
        assert c.now() == 1.0
        await task

    run(main(), timeout=1.0)


def test_tasks_started_together_all_take_part() -> None:
    async def main() -> None:
        c = LockstepClock()
        woke: list[tuple[str, float]] = []

        async def sleeper(name: str, d: float) -> None:
            with c.participant(name):
                await c.sleep_until(d)
                woke.append((name, c.now()))

        await asyncio.gather(sleeper("late", 0.3), sleeper("early", 0.1))
        assert woke == [("early", 0.1), ("late", 0.3)]

    run(main())


def test_participant_exit_releases_time() -> None:
    async def main() -> None:
        c = LockstepClock()
        gate = asyncio.Event()

        async def waiter() -> None:
            with c.participant("waiter"):
                await c.sleep_until(1.0)

        async def leaver() -> None:
            with c.participant("leaver"):
                await gate.wait()

        with c.participant("startup"):
            w = asyncio.create_task(waiter())
            lv = asyncio.create_task(leaver())
            await asyncio.sleep(0)
        await asyncio.sleep(0.01)
        assert c.now() == 0.0 and not w.done()  # the leaver is busy, time holds
        gate.set()
        await asyncio.gather(w, lv)
        assert c.now() == 1.0 and c.participants == []

    run(main())


def test_cancelled_sleeper_is_removed() -> None:
    async def main() -> None:
        c = LockstepClock()

        async def early() -> None:
            with c.participant("early"):
                await c.sleep_until(0.1)

        async def late() -> None:
            with c.participant("late"):
                await c.sleep_until(0.2)

        async def blocker() -> None:
            with c.participant("blocker"):
                await asyncio.sleep(3600)

        b = asyncio.create_task(blocker())
        await asyncio.sleep(0)
        e = asyncio.create_task(early())
        lt = asyncio.create_task(late())
        await asyncio.sleep(0.01)
        assert c.now() == 0.0
        e.cancel()
        b.cancel()  # the blocker leaves: 'late' is the only participant now
        await asyncio.gather(e, b, return_exceptions=True)
        await lt
        assert c.now() == 0.2

    run(main())


def test_duplicate_participant_refused() -> None:
    async def main() -> None:
        c = LockstepClock()
        with c.participant("a"), pytest.raises(RuntimeError, match="already"), c.participant("b"):
            pass

    run(main())


@settings(max_examples=30, deadline=None)
@given(st.lists(st.lists(st.floats(0.001, 10.0), min_size=1, max_size=6), min_size=1, max_size=4))
def test_property_lockstep_trace_is_sorted_and_deterministic(plans: list[list[float]]) -> None:
    def trace() -> list[tuple[int, float]]:
        out: list[tuple[int, float]] = []
        advances: list[float] = []

        async def task(c: LockstepClock, i: int, steps: list[float]) -> None:
            with c.participant(f"t{i}"):
                for s in steps:
                    deadline = c.now() + s
                    await c.sleep_until(deadline)
                    assert c.now() == deadline
                    out.append((i, c.now()))

        async def main() -> None:
            c = LockstepClock()
            c.bind(advances.append)
            await start_all(c, *(task(c, i, p) for i, p in enumerate(plans)))

        run(main())
        assert advances == sorted(advances) and len(set(advances)) == len(advances)
        return out

    a = trace()
    assert [t for _, t in a] == sorted(t for _, t in a)
    assert len(a) == sum(len(p) for p in plans)
    assert a == trace()
