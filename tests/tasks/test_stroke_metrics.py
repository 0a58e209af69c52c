"""Stroke metrics on synthetic paper images: LCR, Solidity, SQI, length and width."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from vista_rt.tasks.stroke import EMPTY_METRICS, largest_component_ratio, measure_stroke, solidity

RES = 0.0005  # m per pixel: 0.5 mm, as the paper image
H, W = 200, 400


def blank() -> np.ndarray:
    return np.zeros((H, W), dtype=np.uint8)


def bar(img: np.ndarray, u0: int, u1: int, v0: int, v1: int) -> np.ndarray:
    img[v0:v1, u0:u1] = 255
    return img


def test_clean_bar_is_one_solid_stroke() -> None:
    m = measure_stroke(bar(blank(), 50, 230, 95, 105), RES)  # 180 x 10 px = 90 x 5 mm
    assert m.n_components == 1
    assert m.lcr == 1.0
    assert m.solidity == pytest.approx(1.0, abs=1e-9)
    assert m.sqi == pytest.approx(1.0, abs=1e-9)
    assert m.length_mm == pytest.approx(90.0, abs=0.5)
    assert m.width_mm == pytest.approx(5.0, abs=0.1)
    assert m.ink_area_mm2 == pytest.approx(90.0 * 5.0)


def test_broken_stroke_has_lcr_below_one() -> None:
    img = bar(blank(), 50, 170, 95, 105)  # 120 px
    bar(img, 180, 240, 95, 105)  # 60 px, after a 10 px gap
    m = measure_stroke(img, RES)
    assert m.n_components == 2
    assert m.lcr == pytest.approx(120 / 180)
    assert m.lcr < 1.0
    assert m.solidity < 1.0  # the gap is inside the convex hull
    assert m.sqi == pytest.approx(math.sqrt(m.lcr * m.solidity))
    assert m.length_mm == pytest.approx(95.0, abs=0.5)  # the span of all ink


def test_dot_is_short_even_though_its_sqi_is_high() -> None:
    img = blank()
    cv2.circle(img, (200, 100), 6, 255, -1)  # a 6.5 mm blot
    m = measure_stroke(img, RES)
    assert m.sqi > 0.9  # solid and connected: "high quality" by SQI alone ...
    assert m.length_mm < 10.0  # ... but nowhere near a stroke


def test_ragged_stroke_has_lower_solidity_than_a_clean_one() -> None:
    rng = np.random.default_rng(3)
    img = blank()
    for u in range(50, 230):  # every column a different height: frayed edges
        half = int(rng.integers(1, 9))
        img[100 - half : 100 + half, u] = 255
    clean = measure_stroke(bar(blank(), 50, 230, 92, 108), RES)
    ragged = measure_stroke(img, RES)
    assert ragged.lcr == 1.0
    assert ragged.solidity < 0.8 < clean.solidity
    assert ragged.sqi < clean.sqi


def test_solidity_counts_pixels_and_stays_at_most_one_on_thin_strokes() -> None:
    # A 2 px line: the polygon areas of contour and hull (cv2.contourArea, through pixel centres)
    # miss half a pixel along every edge, so their ratio is not the pixel solidity. Ours
    # counts ink pixels over the pixels of the filled hull, as skimage's regionprops does.
    img = bar(blank(), 50, 250, 100, 102)
    ours = solidity((img > 0).astype(np.uint8))
    contours, _ = cv2.findContours((img > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull = cv2.convexHull(contours[0])
    polygon_ratio = cv2.contourArea(contours[0]) / cv2.contourArea(hull)
    pixel_over_polygon = float((img > 0).sum()) / cv2.contourArea(hull)
    assert ours == pytest.approx(1.0)
    assert pixel_over_polygon > 1.9  # pixel area vs. polygon area: off by a factor of ~2 at 2 px
    assert polygon_ratio == pytest.approx(1.0)  # equal here only because the line is a rectangle
    # a thin diagonal line: its pixel staircase leaves hull pixels uncovered, never the reverse
    diag = blank()
    cv2.line(diag, (40, 40), (300, 160), 255, 2)
    assert 0.5 < solidity((diag > 0).astype(np.uint8)) <= 1.0


def test_diagonal_stroke_length_follows_its_axis() -> None:
    img = blank()
    cv2.line(img, (50, 40), (290, 160), 255, 8)  # about 9 px wide once rasterised
    m = measure_stroke(img, RES)
    expected = math.hypot(240, 120) * 0.5  # mm
    assert m.length_mm == pytest.approx(expected, rel=0.04)
    assert 4.0 <= m.width_mm <= 5.0


def test_empty_paper_has_zero_metrics() -> None:
    assert measure_stroke(blank(), RES) == EMPTY_METRICS
    assert largest_component_ratio(np.zeros((4, 4), dtype=np.uint8)) == (0.0, 0)
    assert solidity(np.zeros((4, 4), dtype=np.uint8)) == 0.0


def test_bad_inputs_are_refused_with_a_clear_message() -> None:
    with pytest.raises(ValueError, match="2-D"):
        measure_stroke(np.zeros((4, 4, 3), dtype=np.uint8), RES)
    with pytest.raises(ValueError, match="metres per pixel"):
        measure_stroke(blank(), 0.0)
