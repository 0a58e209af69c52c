"""VDF sampling on synthetic finger edges, depth completion, and the oracle perception."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hw.types import EdgeGroundTruth, GripperState
from vista_rt.config import EnergyConfig
from vista_rt.perception.base import Perception, TrackerStatus
from vista_rt.perception.oracle import OraclePerception
from vista_rt.perception.vdf import fill_missing, sample_vdf

LENGTH = 0.06  # finger length (m)


def rest_edge(x: float, m: int = 12) -> np.ndarray:
    y = np.linspace(0.0, LENGTH, m)
    return np.column_stack([np.full(m, x), y, np.zeros(m)])


def bent(rest: np.ndarray, dx: float, dz: float) -> np.ndarray:
    """Quadratic bend growing from 0 at the root to (dx, dz) at the tip."""
    s = (rest[:, 1] / LENGTH) ** 2
    out = rest.copy()
    out[:, 0] += dx * s
    out[:, 2] += dz * s
    return out


def test_rest_gives_zero() -> None:
    left, right = rest_edge(-0.02), rest_edge(0.02)
    vdf = sample_vdf(left, right, left, right, 16)
    assert vdf.shape == (16, 4) and vdf.dtype == np.float32
    assert np.all(vdf == 0.0)


def test_bent_edge_gives_expected_displacement() -> None:
    lr, rr = rest_edge(-0.02, 200), rest_edge(0.02, 200)
    left = bent(lr, dx=-0.004, dz=0.001)  # the left finger bends outward (-x)
    right = bent(rr, dx=0.003, dz=-0.002)
    n = 9
    vdf = sample_vdf(left, right, lr, rr, n)
    s = (np.linspace(0.0, LENGTH, n) / LENGTH) ** 2
    expected = np.column_stack([-0.004 * s, 0.001 * s, 0.003 * s, -0.002 * s])
    np.testing.assert_allclose(vdf, expected, atol=2e-7)  # fine edge: linear resampling error only
    assert vdf[0].tolist() == [0.0, 0.0, 0.0, 0.0]  # the root does not move


def test_pure_translation_along_y_is_not_a_deformation_of_a_straight_edge() -> None:
    lr, rr = rest_edge(-0.02), rest_edge(0.02)
    shifted = lr.copy()
    shifted[:, 1] += 0.005  # slid along its own axis: same x(y), z(y)
    vdf = sample_vdf(shifted, rr, lr, rr, 8)
    assert np.allclose(vdf, 0.0)


def test_unsorted_and_shorter_deformed_edge() -> None:
    lr, rr = rest_edge(-0.02), rest_edge(0.02)
    left = bent(lr, dx=-0.002, dz=0.0)[:8]  # the tip part is not seen
    rng = np.random.default_rng(1)
    left = left[rng.permutation(len(left))]
    vdf = sample_vdf(left, rr, lr, rr, 12)
    y = np.linspace(0.0, LENGTH, 12)
    y_end = lr[7, 1]
    beyond = y > y_end
    assert np.all(vdf[beyond, 0] == pytest.approx(-0.002 * (y_end / LENGTH) ** 2, rel=1e-5))  # held end value
    assert np.all(np.diff(vdf[~beyond, 0]) <= 0)


def test_nan_points_propagate_and_are_filled() -> None:
    lr, rr = rest_edge(-0.02), rest_edge(0.02)
    left = bent(lr, dx=-0.003, dz=0.0)
    left[5:7, 0] = np.nan  # a depth hole
    vdf = sample_vdf(left, rr, lr, rr, 12)
    assert np.isnan(vdf[:, 0]).any() and not np.isnan(vdf[:, 1:]).any()
    filled = fill_missing(vdf)
    assert np.all(np.isfinite(filled))


def test_fill_missing_is_linear_and_holds_edges() -> None:
    v = np.array(
        [
            [np.nan, 1.0, np.nan, 5.0],
            [0.0, np.nan, np.nan, 5.0],
            [np.nan, np.nan, np.nan, 5.0],
            [3.0, 4.0, np.nan, np.inf],
            [np.nan, np.nan, np.nan, 5.0],
        ]
    )
    out = fill_missing(v)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.0, 1.5, 3.0, 3.0])
    np.testing.assert_allclose(out[:, 1], [1.0, 2.0, 3.0, 4.0, 4.0])
    np.testing.assert_allclose(out[:, 2], 0.0)  # all missing -> no deformation
    np.testing.assert_allclose(out[:, 3], 5.0)
    assert out.dtype == np.float32
    assert np.isnan(v[0, 0])  # input untouched


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 20), st.just(4)), elements=st.floats(-1, 1) | st.just(np.nan)))
def test_fill_missing_keeps_valid_entries_and_stays_in_their_range(v: np.ndarray) -> None:
    out = fill_missing(v)
    good = np.isfinite(v)
    np.testing.assert_allclose(out[good], v[good].astype(np.float32))
    for c in range(4):
        col = v[good[:, c], c]
        if col.size:
            assert out[:, c].min() >= np.float32(col.min()) and out[:, c].max() <= np.float32(col.max())


def test_sample_vdf_validates() -> None:
    lr = rest_edge(-0.02)
    with pytest.raises(ValueError, match="n_points"):
        sample_vdf(lr, lr, lr, lr, 1)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        sample_vdf(lr[:, :2], lr, lr, lr, 8)
    bad = lr.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="rest"):
        sample_vdf(lr, lr, bad, lr, 8)


# --------------------------------------------------------------------------- oracle


class StaticWorld:
    """A ground-truth source whose right finger bends by a settable amount."""

    def __init__(self) -> None:
        self.bend = 0.0
        self.t = 0.0

    def edge_ground_truth(self) -> EdgeGroundTruth:
        lr, rr = rest_edge(-0.02, 50), rest_edge(0.02, 50)
        z3 = np.zeros(3)
        return EdgeGroundTruth(
            t_host=self.t,
            width=0.04,
            left=lr,
            right=bent(rr, self.bend, 0.0),
            left_rest=lr,
            right_rest=rr,
            contact_force_left=z3,
            contact_force_right=z3,
            in_contact=self.bend != 0.0,
        )


def test_oracle_perception_output() -> None:
    world = StaticWorld()
    cfg = EnergyConfig()
    oracle = OraclePerception(world, n_points=16, energy=cfg)
    assert isinstance(oracle, Perception) and oracle.name == "oracle"
    g = GripperState(t_host=0.0, t_device=0.0, width=0.04, speed=0.0, force=0.0, moving=False)
    out0 = oracle.process(None, g, 0.0)
    assert out0.status == TrackerStatus.ORACLE and out0.valid and out0.seq == 0
    assert out0.energy == 0.0 and out0.c_t < 0.01 and out0.vdf.shape == (16, 4)
    world.bend, world.t = 0.015, 0.05
    cs = [oracle.process(None, g, world.t) for _ in range(10)]
    assert [o.seq for o in cs] == list(range(1, 11))
    assert cs[-1].t_capture == 0.05
    assert cs[0].energy > cfg.e_mid and cs[-1].c_t > 0.99
    assert np.all(cs[-1].vdf[:, 0] == 0.0) and cs[-1].vdf[-1, 2] == pytest.approx(0.015, rel=1e-5)
    oracle.reset()
    assert oracle.process(None, g, 0.1).seq == 0
