"""Latency statistics: percentiles, wrap-around window, table and structlog output."""

from __future__ import annotations

import math

import numpy as np
import pytest
import structlog
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from vista_rt.runtime.stats import LatencyStats, StageTable


def test_empty_stats_are_nan() -> None:
    s = LatencyStats("policy")
    assert s.count == 0 and math.isnan(s.p50) and math.isnan(s.max) and math.isnan(s.mean)
    assert s.summary()["n"] == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=300))
def test_figures_match_numpy(samples: list[float]) -> None:
    s = LatencyStats("x", capacity=1000)
    for v in samples:
        s.add(v)
    arr = np.array(samples)
    assert s.count == len(samples)
    assert s.p50 == pytest.approx(np.percentile(arr, 50))
    assert s.p99 == pytest.approx(np.percentile(arr, 99))
    assert s.max == arr.max() and s.mean == pytest.approx(arr.mean())
    summ = s.summary()
    assert summ["p99"] == pytest.approx(s.p99) and summ["n"] == len(samples)


def test_wraps_and_keeps_the_most_recent() -> None:
    s = LatencyStats("x", capacity=10)
    for i in range(25):
        s.add(float(i))
    assert s.count == 10 and s.total == 25
    assert s.max == 24.0 and s.mean == pytest.approx(np.mean(np.arange(15, 25)))


def test_preallocated_and_refuses_non_finite() -> None:
    s = LatencyStats("x", capacity=8)
    buf = s._buf
    for i in range(20):
        s.add(i * 1e-3)
    assert s._buf is buf and buf.dtype == np.float64 and buf.shape == (8,)
    with pytest.raises(ValueError, match="finite"):
        s.add(math.nan)
    with pytest.raises(ValueError):
        LatencyStats("x", capacity=0)


def test_table_format_and_order() -> None:
    t = StageTable(capacity=100)
    for v in (0.001, 0.002, 0.003):
        t.stage("capture").add(v)
    t.stage("policy").add(0.0125)
    t.stage("empty")
    assert t.stage("capture") is t.stage("capture")
    assert [r["name"] for r in t.rows()] == ["capture", "policy", "empty"]
    lines = t.format_table().splitlines()
    assert lines[0].split(" | ")[0].strip() == "stage"
    assert [c.strip() for c in lines[2].split("|")] == ["capture", "3", "2.00", "2.98", "3.00"]
    assert [c.strip() for c in lines[3].split("|")] == ["policy", "1", "12.50", "12.50", "12.50"]
    assert [c.strip() for c in lines[4].split("|")] == ["empty", "0", "-", "-", "-"]
    assert len({len(line) for line in lines}) == 1  # aligned


def test_log_emits_one_event_per_stage() -> None:
    structlog.reset_defaults()  # an earlier test (the CLI's) may have configured a level filter
    t = StageTable()
    t.stage("capture").add(0.002)
    t.stage("tick_lateness").add(0.0005)
    with capture_logs() as logs:
        t.log(structlog.get_logger("test"))
    assert [e["stage"] for e in logs] == ["capture", "tick_lateness"]
    assert logs[0]["event"] == "latency" and logs[0]["p50_ms"] == pytest.approx(2.0)
