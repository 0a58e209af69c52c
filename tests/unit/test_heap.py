"""QuietHeap: collections during a run scan only what the run made, and are timed; refreeze
between episodes frees a closed world."""

from __future__ import annotations

import gc
import subprocess
import sys
import textwrap

from vista_rt.runtime.heap import QuietHeap
from vista_rt.runtime.stats import LatencyStats

# In a fresh interpreter: the suite itself keeps the heap frozen around every test.
_OWNER = textwrap.dedent(
    """
    import gc
    from vista_rt.runtime.heap import QuietHeap
    from vista_rt.runtime.stats import LatencyStats

    class Node:
        def __init__(self):
            self.me = self

    assert gc.get_freeze_count() == 0
    stats = LatencyStats("gc_pause")
    setup = [Node() for _ in range(1000)]
    with QuietHeap(stats) as heap:
        assert gc.get_freeze_count() >= len(setup), gc.get_freeze_count()
        loaded = [Node() for _ in range(500)]
        frozen = gc.get_freeze_count()
        heap.freeze()
        assert gc.get_freeze_count() >= frozen + len(loaded)
        gc.collect()
        assert stats.count >= 1, "the collection was not timed"
        # an episode's world, frozen with the rest, then closed: refreeze frees its cycles
        world = [Node() for _ in range(300)]
        heap.freeze()
        timed = stats.count
        del world
        before = gc.get_freeze_count()
        heap.refreeze()
        assert gc.get_freeze_count() <= before - 300, (before, gc.get_freeze_count())
        assert stats.count == timed, "the collection between episodes was timed as a pause"
    assert gc.get_freeze_count() == 0, "the frozen heap leaked past the block"
    n = stats.count
    gc.collect()
    assert stats.count == n, "the timer outlived the block"
    print("ok")
    """
)


class _Node:
    def __init__(self) -> None:
        self.me = self  # a reference cycle: only the collector frees it


def test_the_setup_heap_is_frozen_timed_and_handed_back() -> None:
    out = subprocess.run([sys.executable, "-c", _OWNER], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_a_freeze_the_caller_made_is_left_to_the_caller() -> None:
    assert gc.get_freeze_count() > 0  # the suite froze the heap around this test
    stats = LatencyStats("gc_pause")
    with QuietHeap(stats):
        gc.collect()
    assert stats.count >= 1
    assert gc.get_freeze_count() > 0


def test_cycles_made_during_the_run_are_still_collected() -> None:
    with QuietHeap():
        for _ in range(100):
            _Node()
        assert gc.collect() >= 100
