"""B-spline edge fitting, mask cleaning, per-bin profiles and depth completion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vista_rt.perception.edges import EdgeSpline, FingerShape, clean_mask, count_components, finger_profile
from vista_rt.perception.vdf import fill_missing


def _curve(s: np.ndarray) -> np.ndarray:
    return np.column_stack([-0.04 - 0.003 * s**2, 0.001 * s])


def test_spline_on_fractured_samples_stays_continuous_and_accurate() -> None:
    sp = EdgeSpline()
    s = np.linspace(0, 1, 24)
    v = _curve(s)
    v[5:9] = np.nan  # fractured mask: two gaps, one at an interior knot span
    v[14:17] = np.nan
    coef = sp.fit(s, v)
    assert coef is not None and coef.shape == (sp.n_coef, 2)
    q = np.linspace(0, 1, 101)
    out = sp.evaluate(coef, q)
    assert np.all(np.isfinite(out))
    assert np.max(np.abs(out - _curve(q))) < 1e-4  # 0.1 mm over a 3 mm bend
    assert np.max(np.abs(np.diff(out[:, 0]))) < 2e-4  # no jumps across the gaps


def test_spline_representation_is_fixed_size() -> None:
    sp = EdgeSpline()
    a = sp.fit(np.linspace(0, 1, 24), _curve(np.linspace(0, 1, 24)))
    b = sp.fit(np.linspace(0.1, 0.5, 5), _curve(np.linspace(0.1, 0.5, 5)))
    assert a is not None and b is not None and a.shape == b.shape


def test_spline_needs_two_samples() -> None:
    sp = EdgeSpline()
    assert sp.fit(np.array([0.3, np.nan]), np.array([[0.0, 0.0], [np.nan, 0.0]])) is None


def test_clean_mask_opens_and_drops_small_clusters() -> None:
    m = np.zeros((60, 60), dtype=bool)
    m[10:40, 20:26] = True  # the edge strip
    m[50, 50] = True  # speckle
    m[5:8, 50:53] = True  # small blob (9 px)
    out = clean_mask(m, open_px=3, min_area=12)
    assert out[20, 22] and not out[50, 50] and not out[6, 51]
    assert count_components(out) == 1


def test_finger_profile_recovers_contact_line() -> None:
    shape = FingerShape(length=0.08, half_height=0.011)
    rng = np.random.default_rng(0)
    y = rng.uniform(0, 0.08, 4000)
    x_face = -0.04 + 0.01 * (y / 0.08) ** 2 * 0.1
    face = np.column_stack([x_face[:2000], y[:2000], rng.uniform(-0.011, 0.011, 2000)])
    top = np.column_stack([x_face[2000:] - rng.uniform(0, 0.004, 2000), y[2000:], np.full(2000, 0.011)])
    prof = finger_profile(np.vstack([face, top]), "left", shape)
    ok = np.isfinite(prof.x)
    assert prof.coverage > 0.9
    truth = -0.04 + 0.01 * prof.s**2 * 0.1
    assert np.max(np.abs(prof.x[ok] - truth[ok])) < 3e-4
    assert np.max(np.abs(prof.z[ok])) < 3e-4  # contact line is mid-height


def _strip(rng: np.random.Generator, y0: float, y1: float, n: int = 24) -> np.ndarray:
    """One finger's strip between y0 and y1: contact face at x = -25.8 mm (z over the height),
    top face at z = +11 mm behind it (x from -30 to -26 mm)."""
    face = np.column_stack([np.full(n, -0.0258), rng.uniform(y0, y1, n), rng.uniform(-0.011, 0.009, n)])
    top = np.column_stack([rng.uniform(-0.030, -0.0262, n // 2), rng.uniform(y0, y1, n // 2), np.full(n // 2, 0.011)])
    return np.vstack([face, top])


def test_profile_ignores_a_cluster_of_strays_beyond_the_contact_face() -> None:
    # the object's pixels mislabelled as finger, 2 mm past the face and at the top's height:
    # an upper percentile of x took them for the face and the top face for contact face
    # (millimetres of false dz); the densest-face rule keeps both faces
    shape = FingerShape()
    rng = np.random.default_rng(3)
    y0, y1 = 0.040, 0.0433  # one bin of 24
    strays = np.column_stack([np.linspace(-0.0242, -0.0237, 4), np.full(4, 0.041), [0.0098, 0.011, 0.0123, 0.0135]])
    prof = finger_profile(np.vstack([_strip(rng, y0, y1), strays]), "left", shape)
    i = 12
    assert prof.x[i] == pytest.approx(-0.0258, abs=1e-4)
    assert prof.z[i] == pytest.approx(0.0, abs=1e-4)


def test_profile_of_a_tip_seen_end_on_has_no_height_estimate() -> None:
    # only a vertical face (no flat top face behind it): the height is unknown, not "the
    # highest cluster minus half the height"
    shape = FingerShape()
    rng = np.random.default_rng(4)
    y = rng.uniform(0.0767, 0.08, 13)
    face = np.column_stack([np.full(13, -0.0275), y, rng.uniform(-0.011, 0.005, 13)])
    prof = finger_profile(face, "left", shape)
    assert np.isnan(prof.z[23]) and np.isnan(prof.x[23])


def test_profile_without_contact_face_gives_no_estimate() -> None:
    shape = FingerShape()
    y = np.linspace(0, 0.08, 500)
    top_only = np.column_stack([-0.04 - 0.002 * np.sin(y * 300), y, np.full_like(y, 0.011)])
    prof = finger_profile(top_only, "left", shape)
    assert prof.coverage == 0.0


@settings(max_examples=40, deadline=None)
@given(n=st.integers(4, 40), gaps=st.lists(st.integers(0, 39), max_size=20))
def test_fill_missing_is_linear_between_known_samples(n: int, gaps: list[int]) -> None:
    idx = np.arange(n, dtype=np.float64)
    full = np.column_stack([0.001 * idx, -0.0005 * idx + 0.002])
    holed = full.copy()
    drop = [g for g in gaps if 0 < g < n - 1]
    holed[drop] = np.nan
    out = fill_missing(holed)
    assert np.allclose(out, full, atol=1e-6)  # a linear column is recovered exactly
