"""calibrate-noise-floor end to end on the simulated HAL (short K), including the refusal."""

from __future__ import annotations

import io
from pathlib import Path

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
