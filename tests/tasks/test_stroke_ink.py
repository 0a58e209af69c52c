"""The ink model: deeper pressing writes wider, a light touch breaks up, over-pressing frays."""

from __future__ import annotations

import numpy as np
import pytest

from vista_rt.tasks.stroke import InkModel, InkParams, PaperGeometry, PaperImage, StrokeMetrics

PARAMS = InkParams(w_tip=0.001, w_full=0.007, c_full=0.01)
GEOM = PaperGeometry(center_xy=(0.0, -0.3), half_xy=(0.12, 0.07))


def write(compression: float, seed: int = 0, length: float = 0.08, params: InkParams = PARAMS) -> StrokeMetrics:
    """A straight stroke along -x sampled every 0.4 mm (10 ms at 4 cm/s) at one compression."""
    ink = InkModel(params, PaperImage(GEOM), np.random.default_rng(seed))
    for x in np.arange(0.04, 0.04 - length, -0.0004):
        ink.sample(float(x), -0.3, compression)
    return ink.paper.metrics()


def test_deeper_pressing_writes_a_wider_stroke() -> None:
    light, medium, deep = (write(c) for c in (0.002, 0.005, 0.008))
    assert light.width_mm < medium.width_mm < deep.width_mm
    assert deep.width_mm > 1.6 * light.width_mm
    for m in (light, medium, deep):
        assert m.lcr == 1.0
        assert m.length_mm == pytest.approx(80.0, abs=8.0)
    model = InkModel(PARAMS, PaperImage(GEOM), np.random.default_rng(0))
    widths = [model.width(c) for c in (0.0, 0.002, 0.005, 0.01, 0.02)]
    assert widths == sorted(widths)
    assert widths[0] == PARAMS.w_tip and widths[-1] == widths[-2] == PARAMS.w_full  # saturates


def test_nominal_width_is_about_the_contact_width() -> None:
    m = write(0.005)
    assert m.width_mm == pytest.approx(1000 * (0.001 + 0.006 * 0.5), rel=0.15)


def test_a_light_touch_leaves_a_broken_dry_trace() -> None:
    dry = write(0.0004)  # 4 % of c_full, under the 8 % dry limit
    assert dry.n_components > 3
    assert dry.lcr < 0.6
    assert write(0.0).ink_area_mm2 == 0.0  # touching without compressing leaves nothing


def test_over_pressing_frays_the_edges() -> None:
    normal = [write(0.006, seed=s) for s in range(3)]
    splayed = [write(0.012, seed=s) for s in range(3)]
    assert max(m.solidity for m in splayed) < min(m.solidity for m in normal)
    assert np.mean([m.sqi for m in splayed]) < np.mean([m.sqi for m in normal])


def test_lifting_the_tip_starts_a_new_segment() -> None:
    ink = InkModel(PARAMS, PaperImage(GEOM), np.random.default_rng(0))
    for x in np.arange(0.04, 0.0, -0.0004):
        ink.sample(float(x), -0.3, 0.005)
    ink.lift()
    for x in np.arange(-0.01, -0.05, -0.0004):
        ink.sample(float(x), -0.3, 0.005)
    m = ink.paper.metrics()
    assert m.n_components == 2 and m.lcr < 1.0


def test_the_paper_image_maps_world_x_to_columns_and_far_y_to_row_zero() -> None:
    paper = PaperImage(GEOM)
    assert paper.ink.shape == (280, 480)
    paper.stamp((-0.11, -0.24), 0.004)  # far left corner region
    rows, cols = np.nonzero(paper.ink)
    assert rows.max() < 30 and cols.max() < 30
    u, v = GEOM.to_pixel(0.0, -0.3)
    assert (u, v) == pytest.approx((239.5, 139.5))
    box = paper.take_dirty()
    assert box is not None and box[0] <= cols.min() and box[2] > cols.max()
    assert paper.take_dirty() is None


def test_ink_params_are_validated() -> None:
    with pytest.raises(ValueError, match="w_full"):
        InkParams(w_tip=0.002, w_full=0.001, c_full=0.01)
    with pytest.raises(ValueError, match="c_full"):
        InkParams(w_tip=0.001, w_full=0.005, c_full=0.0)
