"""Latency calibration file: model, file I/O errors, the runtime's corrections, the estimators."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.config import HalConfig
from vista_rt.latency import (
    NO_CALIBRATION,
    Estimate,
    LatencyCalibration,
    LatencyError,
    dump_latency,
    envelope_offset,
    load_latency,
    ramp_onset,
    save_latency,
    summarize,
    table_rows,
)


def est(latency: float, backend: str = "sim", serial: str = "") -> Estimate:
    return Estimate.from_values([latency], method="test", backend=backend, serial=serial)


def calibration() -> LatencyCalibration:
    return LatencyCalibration(
        created=datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC),
        config="config.yaml",
        cameras={"wrist": est(0.012, serial="sim-wrist"), "global": est(0.030)},
        arm_state=est(0.002),
        arm_command=est(0.025),
        gripper_state=est(0.001),
        gripper_command=est(0.040),
        notes=("a note",),
    )


# --------------------------------------------------------------------------- what the runtime applies


def test_corrections_subtract_offsets_and_lead_commands() -> None:
    cal = calibration()
    assert cal.correct_capture_time("wrist", 10.0) == pytest.approx(9.988)
    assert cal.correct_capture_time("global", 10.0) == pytest.approx(9.970)
    assert cal.correct_state_time("arm", 5.0) == pytest.approx(4.998)
    assert cal.correct_state_time("gripper", 5.0) == pytest.approx(4.999)
    assert cal.command_lead() == pytest.approx(0.025)
    assert cal.command_lead("gripper") == pytest.approx(0.040)


def test_missing_entries_apply_as_zero_and_a_negative_lead_is_not_applied() -> None:
    assert NO_CALIBRATION.correct_capture_time("wrist", 3.0) == 3.0
    assert NO_CALIBRATION.correct_state_time("arm", 3.0) == 3.0
    assert NO_CALIBRATION.command_lead("arm") == 0.0
    early = LatencyCalibration(arm_command=est(-0.003))
    assert early.command_lead("arm") == 0.0  # a command can never be sent after it is due


def test_estimate_summarises_percentiles_and_spread() -> None:
    e = Estimate.from_values(np.linspace(0.0, 0.1, 101), method="m", backend="sim")
    assert e.latency_s == e.p50_s == pytest.approx(0.05)
    assert e.p99_s == pytest.approx(0.099)
    assert e.spread_s == pytest.approx(0.098)
    assert e.samples == 101
    with pytest.raises(ValueError, match="no finite measurements"):
        summarize([float("nan")])


def test_entries_and_table_rows_are_in_a_stable_order() -> None:
    cal = calibration()
    names = list(cal.entries())
    assert names == ["camera.global", "camera.wrist", "arm_state", "arm_command", "gripper_state", "gripper_command"]
    rows = table_rows(cal)
    assert rows[1][0] == "camera.wrist" and rows[1][1] == pytest.approx(12.0)


def test_mismatches_name_backend_and_serial_differences() -> None:
    cal = calibration()
    assert cal.mismatches(HalConfig()) == []
    hal = HalConfig.model_validate({"cameras": {"wrist": {"backend": "sim", "serial": "other"}}})
    assert cal.mismatches(hal) == ["camera.wrist: measured on serial 'sim-wrist', configured 'other'"]
    no_wrist = HalConfig.model_validate({"cameras": {"wrist": None}})
    assert "camera.wrist: measured, but that camera is not configured" in cal.mismatches(no_wrist)
    real = LatencyCalibration(arm_command=est(0.01, backend="ur3"))
    assert real.mismatches(HalConfig()) == ["arm_command: measured on backend 'ur3', configured 'sim'"]


# --------------------------------------------------------------------------- file I/O


def test_save_then_load_gives_the_same_calibration(tmp_path: Path) -> None:
    cal = calibration()
    path = tmp_path / "latency.yaml"
    save_latency(path, cal)
    assert path.read_text().startswith("# vista-rt latency calibration")
    assert load_latency(path) == cal
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temporary file, renamed


def test_naive_dates_are_read_as_utc(tmp_path: Path) -> None:
    path = tmp_path / "l.yaml"
    path.write_text("created: 2026-01-02T03:04:05\narm_command: " + _entry_yaml(0.02))
    assert load_latency(path).created.tzinfo is not None


def _entry_yaml(latency: float) -> str:
    return (
        f"{{latency_s: {latency!r}, p50_s: {latency!r}, p99_s: {latency!r}, spread_s: 0.0, samples: 3, "
        "method: m, backend: sim}\n"
    )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("arm_command: [1, 2\n", r"l\.yaml:\d+: invalid YAML"),
        ("- 1\n- 2\n", "expected a mapping written by tools/calibrate_latency.py, got a list"),
        ("", "got an empty file"),
        ("version: 7\n", "version 7 is not supported"),
        ("arm_comand: " + _entry_yaml(0.01), "arm_comand: unknown key"),
        ("arm_command: " + _entry_yaml(9.0), r"arm_command\.latency_s: got 9\.0"),
        ("arm_command: {latency_s: 0.01}\n", r"arm_command\.p50_s: missing \(a value is required\) \(and \d+ more"),
        ("cameras: {left: " + _entry_yaml(0.01).strip() + "}\n", "unknown camera role 'left'"),
        ("arm_command: " + _entry_yaml(0.01).replace("samples: 3", "samples: 0"), r"samples: got 0"),
    ],
)
def test_a_bad_file_is_one_clear_line(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "l.yaml"
    path.write_text(text)
    with pytest.raises(LatencyError) as info:
        load_latency(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"latency file {path}")
    assert re.search(expected, msg), msg


def test_missing_file_and_directory_say_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(LatencyError, match=r"not found \(measure one with tools/calibrate_latency.py --out"):
        load_latency(tmp_path / "nope.yaml")
    with pytest.raises(LatencyError, match="is a directory"):
        load_latency(tmp_path)
    with pytest.raises(LatencyError, match="cannot be written"):
        save_latency(tmp_path / "no" / "dir.yaml", calibration())


def test_dump_is_plain_yaml_without_empty_entries() -> None:
    data = yaml.safe_load(dump_latency(LatencyCalibration(arm_command=est(0.02))))
    assert "arm_state" not in data
    assert data["arm_command"]["latency_s"] == pytest.approx(0.02)
    assert data["version"] == 1


# --------------------------------------------------------------------------- estimators


def limited_ramp(t: np.ndarray, onset: float, v: float, a: float, travel: float) -> np.ndarray:
    """Position of a point that starts at ``onset`` with acceleration ``a`` up to speed ``v``."""
    dt = np.clip(t - onset, 0.0, None)
    t_acc = v / a
    x = np.where(dt < t_acc, 0.5 * a * dt**2, 0.5 * a * t_acc**2 + v * (dt - t_acc))
    return np.minimum(x, travel)


@settings(max_examples=40, deadline=None)
@given(
    onset=st.floats(0.01, 0.2),
    period=st.floats(0.002, 0.02),
    phase=st.floats(0.0, 1.0),
    sign=st.sampled_from([-1.0, 1.0]),
)
def test_ramp_onset_finds_the_line_intercept(onset: float, period: float, phase: float, sign: float) -> None:
    t = np.arange(-0.2 + phase * period, 0.8, period)
    y = 0.05 + sign * limited_ramp(t, onset, v=0.04, a=4.0, travel=0.016)
    found = ramp_onset(t, y, 0.0, min_excursion=0.005)
    assert found is not None
    # the steady ramp's line starts v / (2 a) after the true start (acceleration phase)
    assert found == pytest.approx(onset + 0.04 / 8.0, abs=1e-6)


def test_ramp_onset_with_noise_stays_close() -> None:
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(-0.2, 0.8, 300))
    y = limited_ramp(t, 0.05, v=0.02, a=1e6, travel=0.004) + rng.normal(0, 2e-5, t.size)
    found = ramp_onset(t, y, 0.0, min_excursion=0.001)
    assert found == pytest.approx(0.05, abs=0.003)


def test_ramp_onset_refuses_what_is_not_a_ramp() -> None:
    t = np.linspace(-0.2, 0.8, 200)
    assert ramp_onset(t, np.zeros_like(t), 0.0, min_excursion=1e-3) is None  # no motion
    assert ramp_onset(t, limited_ramp(t, 0.1, 0.01, 1e6, 1e-4), 0.0, min_excursion=1e-3) is None  # too small
    assert ramp_onset(t[t > 0], limited_ramp(t[t > 0], 0.1, 0.01, 1e6, 0.004), 0.0, min_excursion=1e-3) is None
    noisy = np.random.default_rng(0).normal(0.0, 1e-3, t.size)
    assert ramp_onset(t, noisy + limited_ramp(t, 0.1, 0.01, 1e6, 0.002), 0.0, min_excursion=1e-4) is None
    with pytest.raises(ValueError, match="differ in length"):
        ramp_onset(t, t[:-1], 0.0, min_excursion=1.0)


def test_ramp_onset_widens_its_window_when_the_ramp_is_short() -> None:
    t = np.array([-0.1, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    y = np.array([0.0, 0.0, 0.0, 0.1, 0.9, 1.0, 1.0])  # nothing inside 20-80 %: 5-95 % is used
    assert ramp_onset(t, y, 0.05, min_excursion=0.1) == pytest.approx(0.2 - 0.1 / 8.0)
    assert ramp_onset(t, np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]), 0.05, min_excursion=0.1) is None


def test_envelope_offset_recovers_a_drifting_device_clock() -> None:
    rng = np.random.default_rng(1)
    t_dev = np.sort(rng.uniform(1000.0, 1004.0, 2000))
    offset, drift = -955.25, 40e-6
    delay = rng.exponential(0.002, t_dev.size)
    t_host = t_dev + offset + drift * t_dev + delay
    a, b = envelope_offset(t_dev, t_host)
    mapped = t_dev + a + b * t_dev
    assert np.all(t_host - mapped >= -1e-9)  # no sample delivered before it was taken
    truth = t_dev + offset + drift * t_dev
    assert np.max(np.abs(mapped - truth)) < 2e-4
    assert np.median(t_host - mapped) == pytest.approx(np.median(delay), abs=2e-4)
    with pytest.raises(ValueError, match="non-empty"):
        envelope_offset([], [])
