"""calibrate-noise-floor end to end on the simulated HAL (short K), including the refusal."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import yaml

from vista_rt.config import Config
from vista_rt.console import Console
from vista_rt.perception.calibrate import load_calibration, run

pytestmark = pytest.mark.slow


def _cfg(tmp_path: Path, **obj: object) -> Config:
    data: dict[str, object] = {
        "recorder": {"enabled": False},
        "perception": {"calibration_file": str(tmp_path / "c.yaml")},
    }
    if obj:
        data["hal"] = {"sim": {"object": obj}}
    return Config.model_validate(data)


def test_writes_calibration_with_provenance(tmp_path: Path) -> None:
    out, err = io.StringIO(), io.StringIO()
    code = run(_cfg(tmp_path), Console(out, err), seconds=2.5, percentile=99.5)
    assert code == 0, err.getvalue()
    doc = yaml.safe_load((tmp_path / "c.yaml").read_text())
    prov = doc["provenance"]
    assert prov["source"] == "sim" and prov["camera_serial"] and prov["frames"] >= 10 and prov["percentile"] == 99.5
    cal = load_calibration(tmp_path / "c.yaml")
    assert 0 <= cal.tau_noise < 0.001 and cal.k > 0 and cal.e_mid > cal.tau_noise
    assert cal.rest_bias is not None
    assert "p99.5" in out.getvalue()


def test_refuses_when_contact_happens(tmp_path: Path) -> None:
    # a tall object right under the home pose: closing the fingers squeezes it
    out, err = io.StringIO(), io.StringIO()
    code = run(_cfg(tmp_path, height=0.29, width=0.03), Console(out, err), seconds=2.5, percentile=99.5)
    assert code != 0
    assert "contact detected" in err.getvalue() and len(err.getvalue().strip().splitlines()) == 1
    assert not (tmp_path / "c.yaml").exists()


def _recording(energy_mm: float, frames: int = 60) -> object:
    from vista_rt.perception.calibrate import Recording

    rng = np.random.default_rng(1)
    widths = list(np.linspace(0.02, 0.08, frames))
    vdfs = [rng.normal(0.0, 0.0004, (16, 4)) for _ in range(frames)]  # a noisy, uncalibrated camera
    return Recording(widths, vdfs, [0.9] * frames, [energy_mm / 1000.0] * frames, [], 0, "cam", False)


@pytest.mark.parametrize(("energy_mm", "written"), [(0.5, True), (3.0, False)])
def test_refusal_needs_contact_level_energy_not_the_sim_tuned_e_mid(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, energy_mm: float, written: bool
) -> None:
    # the default E_mid (0.2 mm) is tuned for the simulated camera: a real camera's noise before
    # calibration exceeds it (and drives c_t over 0.5) without any contact
    import vista_rt.perception.calibrate as cal

    rec = _recording(energy_mm)

    async def fake_record(cfg: Config, seconds: float) -> object:
        return rec

    monkeypatch.setattr(cal, "record", fake_record)
    out, err = io.StringIO(), io.StringIO()
    cfg = _cfg(tmp_path)
    assert cfg.perception.energy.e_mid * 1000 < energy_mm
    code = run(cfg, Console(out, err), seconds=3.0, percentile=99.5)
    assert (code == 0) is written, err.getvalue()
    assert (tmp_path / "c.yaml").exists() is written
    if written:
        c = load_calibration(tmp_path / "c.yaml")
        assert c.e_mid >= cfg.perception.energy.e_mid and c.tau_noise > 0
    else:
        assert "contact detected" in err.getvalue()
