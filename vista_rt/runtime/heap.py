"""Keep CPython's full garbage collections off the control loop.

A full (generation 2) collection scans every tracked object. A control process holds hundreds
of thousands of them once torch, MuJoCo, the scene and the policy are loaded; a pass over 0.3-0.47
M objects was measured at 100-400 ms on the 2-core CI machine, several missed 20 Hz ticks.
:class:`QuietHeap` collects once before the devices open (nothing is being controlled yet), freezes what survived
(``gc.freeze``: never scanned again), and freezes again, without a collection, once the devices
and the policy are loaded. A collection during an episode then scans only what the episodes made.
Every collection while it is active is timed into a latency stage, so a pause that still
happens shows in the run's figures rather than as unexplained lateness. Between simulated
episodes (each a new world) :meth:`QuietHeap.refreeze` collects the closed world's cycles once,
untimed: no episode is running then.
"""

from __future__ import annotations

import gc
import time
from types import TracebackType
from typing import Any

from vista_rt.runtime.stats import LatencyStats

#: the latency stage the collections are recorded under
GC_STAGE = "gc_pause"


class QuietHeap:
    """``with QuietHeap(stats) as heap: <set up>; heap.freeze(); <run>``."""

    def __init__(self, stats: LatencyStats | None = None) -> None:
        self.stats = stats
        self._started = 0.0
        self._owner = False  # whether this block froze a heap nobody had frozen before it
        self._between = False  # a collection between episodes: not a pause of the control loop

    def _timer(self, phase: str, info: dict[str, Any]) -> None:
        if self._between:
            return
        if phase == "start":
            self._started = time.perf_counter()
        elif self._started:
            if self.stats is not None:
                self.stats.add(time.perf_counter() - self._started)
            self._started = 0.0

    def freeze(self) -> None:
        """Move every object alive now out of the collector's reach (no collection: no pause)."""
        gc.freeze()

    def refreeze(self) -> None:
        """Between episodes: collect what was frozen and has become garbage since (a closed
        simulated world's reference cycles), then freeze what is alive again. One full
        collection, at a moment nothing runs on a deadline."""
        if self._owner:
            self._between = True
            try:
                gc.unfreeze()
                gc.collect()
            finally:
                self._between = False
        gc.freeze()

    def __enter__(self) -> QuietHeap:
        self._owner = gc.get_freeze_count() == 0
        gc.collect()
        gc.freeze()
        gc.callbacks.append(self._timer)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        gc.callbacks.remove(self._timer)
        # A library caller running several sessions in one process must not leak the frozen
        # objects; a caller that froze the heap itself (``unfreeze`` is all or nothing) keeps
        # that freeze and releases it when it is done.
        if self._owner:
            gc.unfreeze()
