"""Clock mapping (sliding-window minimum offset) and drop counting, without a device."""

from __future__ import annotations

import numpy as np
import pytest

from hw.realsense.timesync import ClockMapper, DropCounter


def test_offset_is_the_least_delayed_frame_and_ignores_latency_spikes() -> None:
    rng = np.random.default_rng(0)
    m = ClockMapper(window_s=2.0)
    true_offset = 1234.5
    out = []
    for k in range(120):
        t_dev = 10.0 + k / 30
        latency = 0.004 + rng.exponential(0.002) + (0.08 if k % 17 == 5 else 0.0)  # with spikes
        out.append(m.update(t_dev, t_dev + true_offset + latency))
    offsets = np.array([o.offset for o in out])
    assert offsets[-1] == pytest.approx(true_offset + 0.004, abs=0.002)  # the minimum latency remains
    assert np.all(np.array([o.t_host - o.t_device for o in out[30:]]) < true_offset + 0.008)  # spikes never leak
    t_host = np.array([o.t_host for o in out])
    assert np.all(np.diff(t_host) > 0)


def test_window_follows_drift_and_never_maps_into_the_future() -> None:
    m = ClockMapper(window_s=1.0)
    drift = 1e-3  # 1000 ppm, exaggerated
    last = None
    for k in range(300):
        t_dev = k / 30
        t_rx = t_dev * (1 + drift) + 5.0 + 0.003
        last = m.update(t_dev, t_rx)
        assert last.t_host <= t_rx + 1e-12
    assert last is not None
    # the oldest sample still in the 1 s window sets the offset: it lags the drift by one window
    assert last.offset == pytest.approx(5.003 + drift * (last.t_device - 1.0), abs=drift / 30 + 1e-9)
    assert last.offset > 5.003 + drift * 8.0  # it followed the drift instead of keeping the first sample


def test_backwards_or_jumping_device_clock_resets_but_output_stays_monotone() -> None:
    m = ClockMapper(window_s=2.0, reset_jump_s=1.0)
    a = m.update(100.0, 500.0)
    b = m.update(100.033, 500.033)
    c = m.update(0.0, 500.07)  # device restarted its clock
    assert m.resets == 1
    assert c.offset == pytest.approx(500.07)
    assert a.t_host < b.t_host < c.t_host
    d = m.update(50.0, 500.1)  # a forward jump beyond reset_jump_s
    assert m.resets == 2 and d.offset == pytest.approx(450.1)


def test_drop_counter_counts_gaps_once_per_frame_set_and_tolerates_restarts() -> None:
    d = DropCounter()
    assert d.update({"color": 0, "depth": 0}) == 0
    assert d.update({"color": 1, "depth": 1}) == 0
    assert d.update({"color": 4, "depth": 4}) == 2  # frame sets 2 and 3 lost: counted once, not per stream
    assert d.update({"color": 5, "depth": 7}) == 2  # depth lost two more
    assert d.update({"color": 0, "depth": 0}) == 0  # numbering restarted (replug, playback loop)
    assert d.dropped == 4


def test_window_must_be_positive() -> None:
    with pytest.raises(ValueError, match="window"):
        ClockMapper(window_s=0.0)
