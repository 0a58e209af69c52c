"""Per-stage latency statistics with preallocated storage.

:class:`LatencyStats` keeps the most recent ``capacity`` samples (seconds) in a float64 array
allocated once, so recording a sample on the control path never allocates. Percentiles are
computed on demand over the retained window. :class:`StageTable` groups the stages of one run
(``capture``, ``perception``, ``policy``, ``command``, ``capture_to_command``,
``tick_lateness``, ...) and renders the end-of-run table in milliseconds.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

STANDARD_STAGES: tuple[str, ...] = (
    "capture",
    "perception",
    "policy",
    "command",
    "capture_to_command",
    "tick_lateness",
)


class _Logger(Protocol):
    def info(self, event: str, **kw: Any) -> Any: ...


class LatencyStats:
    """Latency samples of one stage, in seconds; keeps the newest ``capacity`` of them."""

    __slots__ = ("_buf", "_n", "capacity", "name")

    def __init__(self, name: str, capacity: int = 100_000) -> None:
        if capacity < 1:
            raise ValueError(f"LatencyStats capacity must be >= 1, got {capacity}")
        self.name = name
        self.capacity = int(capacity)
        self._buf = np.zeros(self.capacity, dtype=np.float64)
        self._n = 0  # samples ever added

    def add(self, seconds: float) -> None:
        """Record one sample. Non-finite values are refused (they would poison every figure)."""
        value = float(seconds)
        if not math.isfinite(value):
            raise ValueError(f"latency sample for stage {self.name!r} must be finite, got {seconds!r}")
        self._buf[self._n % self.capacity] = value
        self._n += 1

    def reset(self) -> None:
        self._n = 0

    @property
    def count(self) -> int:
        """Samples retained (at most ``capacity``)."""
        return min(self._n, self.capacity)

    @property
    def total(self) -> int:
        """Samples ever added, including those overwritten by newer ones."""
        return self._n

    def _window(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        return self._buf[: self.count]

    def add_many(self, seconds: np.ndarray[Any, np.dtype[np.float64]]) -> None:
        for x in seconds:
            self.add(float(x))

    def samples(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        """A copy of the retained samples (seconds), for benchmarks and plots."""
        return self._window().copy()

    def _percentile(self, q: float) -> float:
        if self.count == 0:
            return math.nan
        return float(np.percentile(self._window(), q))

    @property
    def p50(self) -> float:
        return self._percentile(50.0)

    @property
    def p99(self) -> float:
        return self._percentile(99.0)

    @property
    def max(self) -> float:
        return float(self._window().max()) if self.count else math.nan

    @property
    def mean(self) -> float:
        return float(self._window().mean()) if self.count else math.nan

    def summary(self) -> dict[str, Any]:
        """``name``, ``n`` and ``p50``/``p99``/``max``/``mean`` in seconds (NaN when empty)."""
        if self.count == 0:
            return {"name": self.name, "n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
        w = self._window()
        p50, p99 = np.percentile(w, [50.0, 99.0])
        return {
            "name": self.name,
            "n": self.count,
            "p50": float(p50),
            "p99": float(p99),
            "max": float(w.max()),
            "mean": float(w.mean()),
        }


class StageTable:
    """Named :class:`LatencyStats`, created on first use, reported in creation order."""

    def __init__(self, capacity: int = 100_000, stages: tuple[str, ...] = ()) -> None:
        self.capacity = capacity
        self._stages: dict[str, LatencyStats] = {}
        for name in stages:
            self.stage(name)

    def stage(self, name: str) -> LatencyStats:
        """The stats of ``name``, created empty if it does not exist yet."""
        st = self._stages.get(name)
        if st is None:
            st = LatencyStats(name, self.capacity)
            self._stages[name] = st
        return st

    def __contains__(self, name: object) -> bool:
        return name in self._stages

    def names(self) -> list[str]:
        return list(self._stages)

    def rows(self) -> list[dict[str, Any]]:
        """One :meth:`LatencyStats.summary` per stage, in creation order."""
        return [st.summary() for st in self._stages.values()]

    def format_table(self) -> str:
        """Aligned text table, milliseconds with two decimals: stage | n | p50 | p99 | max."""
        header = ("stage", "n", "p50 ms", "p99 ms", "max ms")
        body: list[tuple[str, ...]] = []
        for row in self.rows():
            body.append(
                (
                    str(row["name"]),
                    str(row["n"]),
                    _ms(row["p50"]),
                    _ms(row["p99"]),
                    _ms(row["max"]),
                )
            )
        widths = [max(len(r[i]) for r in (header, *body)) for i in range(len(header))]

        def fmt(cells: tuple[str, ...]) -> str:
            first = cells[0].ljust(widths[0])
            rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
            return " | ".join([first, *rest])

        rule = "-+-".join("-" * w for w in widths)
        return "\n".join([fmt(header), rule, *(fmt(r) for r in body)])

    def log(self, logger: _Logger) -> None:
        """One ``latency`` event per stage, figures in milliseconds."""
        for row in self.rows():
            logger.info(
                "latency",
                stage=row["name"],
                n=row["n"],
                p50_ms=_ms_value(row["p50"]),
                p99_ms=_ms_value(row["p99"]),
                max_ms=_ms_value(row["max"]),
                mean_ms=_ms_value(row["mean"]),
            )


def _ms_value(seconds: float) -> float | None:
    return None if math.isnan(seconds) else round(seconds * 1e3, 3)


def _ms(seconds: float) -> str:
    return "-" if math.isnan(seconds) else f"{seconds * 1e3:.2f}"
