"""Vision engine pieces: depth samples back-projected at their own pixels, the opening at the
frame's capture time, the root anchor, and repeated frames that measure nothing new."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hw.types import GripperState, RGBDFrame
from vista_rt.config import EnergyConfig
from vista_rt.perception.engine import VisionPerception, WidthHistory, anchor_root
from vista_rt.perception.segnet import INPUT_HW, SegNet


def _grip(t: float, width: float, speed: float = 0.0) -> GripperState:
    return GripperState(t_host=t, t_device=t, width=width, speed=speed, force=0.0, moving=speed != 0.0)


def _engine(K: np.ndarray | None = None, T: np.ndarray | None = None) -> VisionPerception:
    K = K if K is not None else np.array([[200.0, 0.0, 211.5], [0.0, 200.0, 119.5], [0.0, 0.0, 1.0]])
    return VisionPerception(SegNet(), K, np.eye(4) if T is None else T, 16, EnergyConfig())


@pytest.mark.parametrize("full_hw", [(240, 424), (480, 640), (241, 425)])
def test_depth_samples_are_the_pixels_inter_nearest_reads(full_hw: tuple[int, int]) -> None:
    eng = _engine()
    h, w = full_hw
    idx = np.arange(h * w, dtype=np.float32).reshape(h, w)
    rows, cols = eng._grid(full_hw)
    ref = cv2.resize(idx, (INPUT_HW[1], INPUT_HW[0]), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(idx[rows[:, None], cols[None, :]], ref)


def test_back_projection_uses_the_sampled_pixel_exactly() -> None:
    # a plane z = 0.1 m seen head-on: every back-projected point must land where the full-
    # resolution pixel it came from looks (no half-pixel shift from the downscaling)
    K = np.array([[216.0, 0.0, 211.5], [0.0, 216.0, 119.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[2, 3] = -0.1  # the plane is the finger plane z = 0 of G
    eng = _engine(K, T)
    depth = np.full((240, 424), 0.1, dtype=np.float32)
    rows, cols = eng._grid(depth.shape)
    d_small = depth[rows[:, None], cols[None, :]]
    mask = np.zeros(INPUT_HW, dtype=bool)
    mask[60, 100] = True
    pts = eng.points_of(mask, d_small, depth.shape)
    assert pts.shape == (1, 3)
    u, v = cols[100], rows[60]
    np.testing.assert_allclose(pts[0], [(u - K[0, 2]) * 0.1 / K[0, 0], (v - K[1, 2]) * 0.1 / K[1, 1], 0.0], atol=1e-8)


def test_width_history_reads_the_opening_at_the_frame_time() -> None:
    wh = WidthHistory()
    with pytest.raises(ValueError):
        wh.at(0.0)
    wh.add(_grip(1.00, 0.050, speed=-0.025))
    wh.add(_grip(1.05, 0.04875, speed=-0.025))
    wh.add(_grip(1.10, 0.0475, speed=-0.025))
    assert wh.at(1.05) == pytest.approx(0.04875)
    assert wh.at(1.075) == pytest.approx(0.048125)  # between two states: interpolated
    assert wh.at(0.5) == pytest.approx(0.050)  # before the oldest: held
    assert wh.at(1.12) == pytest.approx(0.0475 - 0.025 * 0.02)  # after the newest: measured speed
    assert wh.at(5.0) == pytest.approx(0.0475 - 0.025 * wh.max_extrapolate_s)  # bounded
    wh.add(_grip(0.0, 0.08))  # time went backwards: a new episode
    assert wh.at(1.0) == pytest.approx(0.08 + 0.0)


def test_root_anchor_fills_a_hidden_root_only() -> None:
    raw = np.full((6, 4), np.nan, dtype=np.float32)
    raw[3:, 0] = [-0.003, -0.004, -0.004]  # left x: only the tip half seen
    raw[3:, 1] = 0.0
    raw[:, 2] = 0.001  # right x: all seen
    raw[:, 3] = 0.0
    out = anchor_root(raw)
    assert out[0, 0] == 0.0 and out[0, 1] == 0.0 and np.isnan(out[1, 0])
    np.testing.assert_array_equal(out[:, 2], raw[:, 2])  # an observed root is left alone
    bias = np.full((6, 4), 0.0005)
    assert anchor_root(raw, bias)[0, 0] == pytest.approx(0.0005)
    hidden = np.full((6, 4), np.nan, dtype=np.float32)
    assert np.isnan(anchor_root(hidden)).all()  # nothing seen: stays unknown


def test_a_repeated_frame_advances_neither_tracker_nor_confidence() -> None:
    eng = _engine()
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, (240, 424, 3), dtype=np.uint8)
    depth = np.full((240, 424), 0.1, dtype=np.float32)
    a = eng.process(RGBDFrame(7, 1.0, 1.0, color, depth, "s"), _grip(1.05, 0.05), 1.066)
    transitions = list(eng.tracker.memory.transitions)
    b = eng.process(RGBDFrame(7, 1.0, 1.0, color, depth, "s"), _grip(1.10, 0.05), 1.116)
    assert b.seq == a.seq + 1
    assert (b.t_capture, b.c_t, b.c_raw, b.status, b.valid) == (a.t_capture, a.c_t, a.c_raw, a.status, a.valid)
    np.testing.assert_array_equal(a.vdf, b.vdf)
    assert eng.tracker.memory.transitions == transitions
    c = eng.process(RGBDFrame(8, 1.05, 1.05, color, depth, "s"), _grip(1.15, 0.05), 1.166)
    assert c.t_capture == 1.05 and c.seq == b.seq + 1
