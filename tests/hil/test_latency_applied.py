"""A latency calibration file changes what the runtime does: capture times are corrected by
each camera's offset (arm waypoints are also sent early by the command latency)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.hil.harness import make_config, run
from vista_rt.latency import Estimate, LatencyCalibration, save_latency

pytestmark = [pytest.mark.hil, pytest.mark.slow]


def est(value: float) -> Estimate:
    return Estimate.from_values([value], method="test", backend="sim")


def test_calibrated_capture_offset_is_applied(tmp_path: Path) -> None:
    path = tmp_path / "latency.yaml"
    save_latency(path, LatencyCalibration(time_mode="lockstep", cameras={"global": est(0.02)}, arm_command=est(0.03)))
    r = run(make_config(tmp_path, runtime__latency_file=str(path), task__time_limit_s=3.0))
    assert r.recording is not None
    ep = r.recording.episode(0)
    cam = ep.stream("camera/global")
    # in lockstep a frame's device time is its exposure time: the ring holds it 20 ms earlier
    assert np.allclose(cam.t, cam["t_device"] - 0.02, atol=1e-9)
    wrist = ep.stream("camera/wrist")
    assert np.allclose(wrist.t, wrist["t_device"], atol=1e-9)  # no entry for the wrist: unchanged


def test_a_bad_latency_file_is_one_clear_error(tmp_path: Path) -> None:
    import vista_rt.app as app

    bad = tmp_path / "latency.yaml"
    bad.write_text("version: 1\narm_command: {latency_s: nine}\n")
    with pytest.raises(app.SetupError, match="latency"):
        run(make_config(tmp_path, runtime__latency_file=str(bad)))
