"""Farthest-point sampling: a subset without duplicates, seeded, covering better than random."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vista_rt.perception.sampling import (
    covering_radius,
    farthest_point_sampling,
    sample_cloud,
    voxel_representatives,
)

coords = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, width=32)
clouds = st.integers(min_value=1, max_value=120).flatmap(lambda n: hnp.arrays(np.float64, (n, 3), elements=coords))


def surface(n: int, seed: int = 0) -> np.ndarray:
    """A wavy 20 x 20 cm patch with a dense clump, like a tabletop scene seen from above."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.1, 0.1, (n, 2))
    xy[: n // 3] = rng.normal(0.05, 0.004, (n // 3, 2))  # a third of the points in a 1 cm clump
    z = 0.02 * np.sin(40 * xy[:, 0]) + rng.normal(0, 0.0005, n)
    return np.c_[xy, z]


def min_separation(points: np.ndarray) -> float:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(points=clouds, k=st.integers(min_value=1, max_value=130), seed=st.integers(0, 2**16))
def test_exact_fps_is_a_duplicate_free_subset_with_the_farthest_point_property(
    points: np.ndarray, k: int, seed: int
) -> None:
    idx = farthest_point_sampling(points, k, seed=seed, max_candidates=None)
    n = points.shape[0]
    assert idx.shape == (min(k, n),)
    assert np.all((idx >= 0) & (idx < n))
    assert len(set(idx.tolist())) == idx.shape[0]  # no index twice, even among duplicate points
    sample = points[idx]
    radius = covering_radius(points, sample)
    if idx.shape[0] >= 2:
        # greedy FPS: the picked points are pairwise at least as far apart as the covering radius
        # (rounding of |x|^2 - 2 x.p + |p|^2 is ~1e-8 on unit-scale clouds)
        assert radius <= min_separation(sample) + 1e-6
    # Gonzalez: within 2x of the best k-subset, hence of any other one (here: a random one)
    other = np.random.default_rng(seed).choice(n, idx.shape[0], replace=False)
    assert radius <= 2.0 * covering_radius(points, points[other]) + 1e-6


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2050, 6000), k=st.sampled_from([64, 256, 512]), seed=st.integers(0, 2**16))
def test_voxel_thinned_fps_is_a_subset_without_duplicates(n: int, k: int, seed: int) -> None:
    points = surface(n, seed)
    idx = farthest_point_sampling(points, k, seed=seed)
    assert idx.shape == (k,)
    assert len(set(idx.tolist())) == k
    assert np.all((idx >= 0) & (idx < n))


def test_coverage_is_better_than_random_on_a_clumped_cloud() -> None:
    points = surface(8000)
    n, k = points.shape[0], 512
    rng = np.random.default_rng(1)
    fast = covering_radius(points, points[farthest_point_sampling(points, k, seed=0)])  # voxel-thinned first
    exact = covering_radius(points, points[farthest_point_sampling(points, k, seed=0, max_candidates=None)])
    random = np.median([covering_radius(points, points[rng.choice(n, k, replace=False)]) for _ in range(3)])
    assert exact < 0.5 * random
    assert fast < 0.7 * random
    assert fast < 1.6 * exact  # thinning costs little coverage


def test_the_start_point_is_seeded() -> None:
    points = surface(3000)
    a = farthest_point_sampling(points, 100, seed=7)
    b = farthest_point_sampling(points, 100, seed=7)
    np.testing.assert_array_equal(a, b)
    firsts = {int(farthest_point_sampling(points, 5, seed=s, max_candidates=None)[0]) for s in range(8)}
    assert len(firsts) > 1
    assert int(farthest_point_sampling(points, 5, start=42, max_candidates=None)[0]) == 42


def test_voxel_thinning_reaches_about_the_target() -> None:
    points = surface(20000)
    reps = voxel_representatives(points, 2048)
    assert 2048 / 1.5 <= reps.shape[0] <= 2048 * 1.5
    assert np.all(np.diff(reps) > 0)


def test_sample_cloud_fixed_size_with_colour_columns() -> None:
    pts = np.c_[surface(500), np.random.default_rng(0).uniform(0, 1, (500, 3))]
    out = sample_cloud(pts, 128, seed=0)
    assert out.shape == (128, 6) and out.dtype == np.float32
    rows = {tuple(r) for r in pts.astype(np.float32)}
    assert all(tuple(r) in rows for r in out)  # rows (with their colours) come from the input
    small = sample_cloud(pts[:10], 32, seed=0)
    assert small.shape == (32, 6)
    assert len({tuple(r) for r in small}) == 10  # all 10 points, repeated to fill the size
    empty = sample_cloud(np.zeros((0, 3)), 16)
    assert empty.shape == (16, 3) and not empty.any()


@pytest.mark.parametrize(
    ("points", "k", "match"),
    [
        (np.zeros((0, 3)), 4, "empty"),
        (np.zeros((5, 2)), 4, "shape"),
        (np.array([[0.0, 0.0, np.nan]]), 1, "NaN"),
        (np.zeros((5, 3)), 0, "k must be"),
    ],
)
def test_bad_input_is_refused(points: np.ndarray, k: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        farthest_point_sampling(points, k)
