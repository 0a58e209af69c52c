"""The normaliser: round trip, training range to [-1, 1], floors, VDF zero kept, colour kept."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vista_rt.learning.normaliser import (
    ACTION_FLOOR_RELATIVE,
    FieldStats,
    Normaliser,
    cloud_stats,
    minmax_stats,
    symmetric_stats,
)


def test_round_trip_and_training_range() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform([-0.1, 0.2, 3.1, 0.0, -0.004], [0.1, 0.4, 3.1, 0.0, 0.004], size=(200, 5))
    stats = minmax_stats(x, [1e-3, 1e-3, 1e-2, 1e-2, 1e-5])
    n = Normaliser({"a": 5})
    n.set_stats({"a": stats})
    t = torch.as_tensor(x, dtype=torch.float32)
    y = n.normalise("a", t)
    assert torch.allclose(n.unnormalise("a", y), t, atol=1e-6)
    assert y[:, [0, 1, 4]].min() >= -1 - 1e-5 and y[:, [0, 1, 4]].max() <= 1 + 1e-5
    assert torch.allclose(y[:, [0, 1, 4]].amin(0), torch.tensor(-1.0), atol=1e-4)
    # constant dims are neither blown up nor left unscaled: they map to 0 with the floor as scale
    assert torch.allclose(y[:, 2:4], torch.zeros(200, 2), atol=1e-4)
    assert stats.half[2] == 1e-2 and stats.center[2] == pytest.approx(3.1)


def test_millimetre_increments_are_scaled_to_the_unit_range() -> None:
    inc = np.array([[0.0], [-0.00005], [0.00005], [0.0]])  # +-0.05 mm: DP3 leaves range < 1e-4 unscaled
    s = minmax_stats(inc, ACTION_FLOOR_RELATIVE[-1])
    n = Normaliser({"g": 1})
    n.set_stats({"g": s})
    y = n.normalise("g", torch.tensor(inc, dtype=torch.float32))
    assert torch.allclose(y.flatten(), torch.tensor([0.0, -1.0, 1.0, 0.0]), atol=1e-4)


def test_vdf_zero_stays_zero_and_cloud_colour_passes() -> None:
    rng = np.random.default_rng(1)
    v = symmetric_stats(rng.normal(0.001, 0.002, size=(30, 8, 4)), 1e-4)
    assert np.all(v.center == 0) and np.all(v.half > 0)
    cloud = rng.uniform(0, 1, size=(4, 50, 6))
    c = cloud_stats(cloud)
    n = Normaliser({"vdf": 4, "pc": 6})
    n.set_stats({"vdf": v, "pc": c})
    assert torch.equal(n.normalise("vdf", torch.zeros(2, 4)), torch.zeros(2, 4))
    pts = torch.as_tensor(cloud, dtype=torch.float32)
    out = n.normalise("pc", pts)
    assert torch.equal(out[..., 3:], pts[..., 3:])
    assert out[..., :3].abs().max() <= 1 + 1e-5


def test_bad_stats_are_refused() -> None:
    n = Normaliser({"a": 3})
    with pytest.raises(ValueError, match="lack fields: a"):
        n.set_stats({})
    with pytest.raises(ValueError, match="stats of 2 channels, expected 3"):
        n.set_stats({"a": minmax_stats(np.zeros((4, 2)), 1.0)})
    with pytest.raises(KeyError, match="no field 'b'"):
        n.normalise("b", torch.zeros(3))
    s = minmax_stats(np.arange(6.0).reshape(2, 3), 0.1)
    assert FieldStats.from_json(s.to_json()).half.tolist() == s.half.tolist()
