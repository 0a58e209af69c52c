"""Ring buffer: reference-model property test, overwrites, torn reads across threads and processes."""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.ring import RingBuffer, TornReadError

SMALL = {"x": ((3,), np.float64), "n": ((), np.int64)}
# wide records so that a write spans many bytecodes / memory lines
WIDE = {"a": ((256,), np.int64), "b": ((16, 16), np.float64), "c": ((), np.int32)}


def wide_values(seq: int) -> dict[str, Any]:
    return {"a": np.full(256, seq, np.int64), "b": np.full((16, 16), float(seq)), "c": np.int32(seq)}


def consistent(seq: int, t: float, values: dict[str, np.ndarray[Any, Any]]) -> bool:
    return (
        t == float(seq)
        and bool(np.all(values["a"] == seq))
        and bool(np.all(values["b"] == float(seq)))
        and int(values["c"]) == seq
    )


# --------------------------------------------------------------------------- reference model

ops = st.lists(
    st.one_of(
        st.tuples(st.just("write"), st.floats(-100.0, 100.0)),
        st.tuples(st.just("read"), st.floats(-120.0, 120.0)),
    ),
    max_size=60,
)


@settings(max_examples=150, deadline=None)
@given(capacity=st.integers(1, 9), script=ops, k=st.integers(1, 12))
def test_matches_reference_list(capacity: int, script: list[tuple[str, float]], k: int) -> None:
    ring = RingBuffer(SMALL, capacity)
    ref: list[tuple[float, np.ndarray[Any, Any], int]] = []  # every record ever written
    for op, value in script:
        if op == "write":
            x = np.array([value, -value, len(ref)])
            assert ring.write(value, x=x, n=len(ref)) == len(ref)
            ref.append((value, x, len(ref)))
            continue
        kept = ref[-capacity:]
        assert ring.count == len(ref) and len(ring) == len(kept)
        assert ring.overwrites == len(ref) - len(kept)
        latest = ring.latest()
        if not kept:
            assert latest is None and ring.nearest(value) is None and len(ring.last(k)) == 0
            continue
        assert latest is not None and latest.seq == len(ref) - 1 and latest.t == kept[-1][0]
        np.testing.assert_array_equal(latest["x"], kept[-1][1])
        batch = ring.last(k)
        want = kept[-k:]
        assert list(batch.seq) == [r[2] for r in want]
        assert list(batch.t) == [r[0] for r in want]
        np.testing.assert_array_equal(batch["x"], np.stack([r[1] for r in want]))
        assert list(batch["n"]) == [r[2] for r in want]
        near = ring.nearest(value)
        best = min(kept, key=lambda r: abs(r[0] - value))  # first (oldest) on ties, like the ring
        assert near is not None and near.seq == best[2]
        assert ring.get(len(ref) - len(kept)) is not None
        if len(ref) > len(kept):
            assert ring.get(len(ref) - len(kept) - 1) is None  # evicted
        assert ring.get(len(ref)) is None  # not yet written


def test_validation_and_read_copies() -> None:
    with pytest.raises(ValueError):
        RingBuffer(SMALL, 0)
    with pytest.raises(ValueError):
        RingBuffer({}, 4)
    ring = RingBuffer(SMALL, 4)
    with pytest.raises(KeyError, match="missing"):
        ring.write(0.0, x=np.zeros(3))
    with pytest.raises(ValueError):
        ring.last(0)
    ring.write(1.0, x=np.ones(3), n=1)
    e = ring.latest()
    assert e is not None
    e["x"][:] = 99.0  # readers get copies
    again = ring.latest()
    assert again is not None and np.all(again["x"] == 1.0)


def test_overwrites_counted() -> None:
    ring = RingBuffer(SMALL, 5)
    for i in range(12):
        ring.write(float(i), x=np.zeros(3), n=i)
    assert ring.count == 12 and len(ring) == 5 and ring.overwrites == 7
    assert list(ring.last(100).seq) == [7, 8, 9, 10, 11]


# --------------------------------------------------------------------------- torn reads


def _check_reads(ring: RingBuffer, writing: Callable[[], bool], until_count: int) -> tuple[int, int, list[str]]:
    """Read every way until the writer is done.

    Returns (consistent reads, reads refused with TornReadError, inconsistencies). A refusal
    is allowed (the writer lapped the reader for every retry); a torn record never is.
    """
    bad: list[str] = []
    reads = refused = 0
    deadline = time.monotonic() + 60.0
    while ring.count < until_count and writing() and time.monotonic() < deadline:
        try:
            e = ring.latest()
            if e is not None:
                reads += 1
                if not consistent(e.seq, e.t, e.values):
                    bad.append(f"latest seq {e.seq}")
            near = ring.nearest(float(ring.count) - 2.0)
            if near is not None:
                reads += 1
                if not consistent(near.seq, near.t, near.values):
                    bad.append(f"nearest seq {near.seq}")
            b = ring.last(3)
        except TornReadError:
            refused += 1
            continue
        reads += len(b)
        for i in range(len(b)):
            s = int(b.seq[i])
            if not consistent(s, float(b.t[i]), {k: v[i] for k, v in b.values.items()}):
                bad.append(f"last seq {s}")
        if len(b) > 1 and not np.all(np.diff(b.seq) == 1):
            bad.append(f"last(3) not consecutive: {b.seq}")
    return reads, refused, bad


def test_no_torn_reads_between_threads() -> None:
    n = 30_000
    ring = RingBuffer(WIDE, 4)
    stop = threading.Event()

    def writer() -> None:
        try:
            for seq in range(n):
                ring.write(float(seq), **wide_values(seq))
        finally:
            stop.set()

    th = threading.Thread(target=writer)
    th.start()
    reads, _, bad = _check_reads(ring, lambda: not stop.is_set(), n)
    th.join()
    assert bad == []
    assert reads > 0 and ring.count == n and ring.overwrites == n - 4


def _shm_writer(name: str, n: int, ready: Any) -> None:
    ring = RingBuffer(WIDE, 4, shm_name=name, create=False)
    ready.wait()
    try:
        for seq in range(n):
            ring.write(float(seq), **wide_values(seq))
    finally:
        ring.close()


def test_no_torn_reads_across_processes_in_shared_memory() -> None:
    n = 40_000
    name = f"vista-test-{uuid.uuid4().hex[:12]}"
    ring = RingBuffer(WIDE, 4, shm_name=name, create=True)
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=_shm_writer, args=(name, n, ready), daemon=True)
    try:
        proc.start()
        ready.set()
        reads, refused, bad = _check_reads(ring, proc.is_alive, n)
        proc.join(timeout=30)
        assert proc.exitcode == 0
        assert bad == []
        assert reads > 0
        print(f"shared-memory reads: {reads} consistent, {refused} refused (writer lapped the reader)")
        assert ring.count == n and ring.overwrites == n - 4
        last = ring.latest()
        assert last is not None and last.seq == n - 1 and consistent(last.seq, last.t, last.values)
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
        ring.close()
        ring.close()  # idempotent
