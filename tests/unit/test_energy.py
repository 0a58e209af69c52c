"""Energy Aggregation Denoising: the paper's equations and their properties."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vista_rt.config import EnergyConfig
from vista_rt.perception.energy import EnergyGate, raw_confidence, spatial_energy

vdfs = st.integers(1, 32).flatmap(
    lambda n: arrays(np.float64, (n, 4), elements=st.floats(-0.02, 0.02, allow_nan=False, allow_infinity=False))
)
taus = st.floats(0.0, 0.03)


def test_energy_matches_the_formula_by_hand() -> None:
    vdf = np.zeros((4, 4))
    vdf[0] = [0.003, 0.004, 0.0, 0.0]  # |d| = 0.005
    vdf[1] = [0.0, 0.0, 0.0, 0.0002]  # below tau
    vdf[2] = [0.001, 0.0, 0.0, 0.0]  # |d| = tau exactly -> 0
    expected = (0.005 - 0.001) / 4
    assert spatial_energy(vdf, 0.001) == pytest.approx(expected, rel=1e-12)


def test_energy_uses_the_4_vector_norm_not_per_finger() -> None:
    vdf = np.array([[0.003, 0.0, 0.004, 0.0]])
    assert spatial_energy(vdf, 0.0) == pytest.approx(0.005)


@settings(max_examples=150, deadline=None)
@given(vdfs, taus)
def test_energy_non_negative(vdf: np.ndarray, tau: float) -> None:
    assert spatial_energy(vdf, tau) >= 0.0


@settings(max_examples=150, deadline=None)
@given(vdfs, taus, taus)
def test_energy_non_increasing_in_tau(vdf: np.ndarray, t1: float, t2: float) -> None:
    lo, hi = sorted((t1, t2))
    assert spatial_energy(vdf, hi) <= spatial_energy(vdf, lo) + 1e-15


@settings(max_examples=150, deadline=None)
@given(vdfs)
def test_energy_zero_when_all_below_tau(vdf: np.ndarray) -> None:
    tau = float(np.linalg.norm(vdf, axis=1).max())
    assert spatial_energy(vdf, tau) == 0.0


@settings(max_examples=100, deadline=None)
@given(vdfs, taus, st.data())
def test_energy_permutation_invariant(vdf: np.ndarray, tau: float, data: st.DataObject) -> None:
    perm = np.array(data.draw(st.permutations(range(len(vdf)))))
    assert spatial_energy(vdf[perm], tau) == pytest.approx(spatial_energy(vdf, tau), rel=1e-12, abs=1e-18)


def test_energy_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        spatial_energy(np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="NaN"):
        spatial_energy(np.full((3, 4), np.nan), 0.0)
    with pytest.raises(ValueError, match="tau"):
        spatial_energy(np.zeros((3, 4)), -1.0)


def test_raw_confidence_values_and_stability() -> None:
    assert raw_confidence(0.0015, 0.0015, 4000.0) == 0.5
    assert raw_confidence(1.0, 0.0, 1e6) == 1.0
    assert raw_confidence(-1.0, 0.0, 1e6) == 0.0
    assert raw_confidence(0.0, 1e300, 1e300) == 0.0  # k(E - E_mid) = -inf
    x = 2.0
    assert raw_confidence(x, 0.0, 1.0) == pytest.approx(1.0 / (1.0 + math.exp(-x)), rel=1e-15)
    assert raw_confidence(-x, 0.0, 1.0) == pytest.approx(1.0 / (1.0 + math.exp(x)), rel=1e-15)
    with pytest.raises(ValueError):
        raw_confidence(math.nan, 0.0, 1.0)


@given(st.floats(-1.0, 1.0), st.floats(0.0, 0.01), st.floats(1e-3, 1e7))
def test_raw_confidence_in_unit_interval_and_monotone(e: float, e_mid: float, k: float) -> None:
    c = raw_confidence(e, e_mid, k)
    assert 0.0 <= c <= 1.0
    assert raw_confidence(e + 1e-3, e_mid, k) >= c


def test_gate_ema_by_hand() -> None:
    cfg = EnergyConfig(tau_noise=0.0, e_mid=0.001, k=1000.0, alpha=0.5)
    gate = EnergyGate(cfg)
    vdf = np.zeros((8, 4))
    vdf[:, 0] = 0.002  # E = 0.002 -> c_raw = sigmoid(1)
    c_raw = 1.0 / (1.0 + math.exp(-1.0))
    r1 = gate.update(vdf)
    assert r1.energy == pytest.approx(0.002) and r1.c_raw == pytest.approx(c_raw)
    assert r1.c == pytest.approx(0.5 * c_raw)  # c_0 = 0
    r2 = gate.update(vdf)
    assert r2.c == pytest.approx(0.5 * c_raw + 0.5 * 0.5 * c_raw)
    gate.reset()
    assert gate.c == 0.0


@settings(max_examples=60, deadline=None)
@given(vdfs, st.floats(0.01, 1.0))
def test_gate_ema_converges_to_c_raw_and_stays_in_unit_interval(vdf: np.ndarray, alpha: float) -> None:
    gate = EnergyGate(EnergyConfig(alpha=alpha))
    target = raw_confidence(spatial_energy(vdf, gate.cfg.tau_noise), gate.cfg.e_mid, gate.cfg.k)
    prev_err = abs(target)
    for _ in range(3000):
        r = gate.update(vdf)
        assert 0.0 <= r.c <= 1.0
        err = abs(r.c - target)
        assert err <= prev_err + 1e-15  # monotone approach
        prev_err = err
        if err < 1e-9:
            break
    assert abs(gate.c - target) < 1e-6


def test_decay_drives_confidence_to_zero() -> None:
    gate = EnergyGate(EnergyConfig(alpha=0.5))
    vdf = np.full((8, 4), 0.01)
    for _ in range(20):
        gate.update(vdf)
    assert gate.c > 0.99
    cs = []
    for _ in range(40):
        r = gate.decay()
        assert r.c_raw == 0.0 and math.isnan(r.energy)
        cs.append(r.c)
    assert all(b < a for a, b in itertools.pairwise(cs)) and cs[-1] < 1e-9


def test_contact_separates_from_noise() -> None:
    """The mechanism's purpose: isolated outliers stay gated, coherent deformation does not.

    How large an isolated outlier the field average absorbs scales with the sigmoid centre:
    one point of N displaced by ``d`` adds ``(d - tau_noise) / N`` to the energy, so with the
    sim camera's E_mid of 0.2 mm a single point up to ~3 mm stays below it (the old 1.5 mm
    centre absorbed ~24 mm, at the price of detecting contact 5 frames late)."""
    cfg = EnergyConfig()
    n = 16
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, cfg.tau_noise / 4, size=(n, 4))
    outlier = noise.copy()
    outlier[3] = [0.5 * n * cfg.e_mid, 0.0, 0.0, 0.0]  # one large tracking outlier (1.6 mm)
    contact = noise.copy()
    contact[4:12, 0] += 0.006
    contact[4:12, 2] -= 0.006  # both fingers bend over a region
    assert raw_confidence(spatial_energy(noise, cfg.tau_noise), cfg.e_mid, cfg.k) < 0.01
    assert raw_confidence(spatial_energy(outlier, cfg.tau_noise), cfg.e_mid, cfg.k) < 0.5
    assert raw_confidence(spatial_energy(contact, cfg.tau_noise), cfg.e_mid, cfg.k) > 0.99
