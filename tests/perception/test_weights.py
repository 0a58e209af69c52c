"""Safe weight loading: the shipped file loads; tampered, corrupt or mismatched files are refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vista_rt.perception.segnet import SegNet, count_parameters
from vista_rt.perception.weights import DEFAULT_WEIGHTS, WeightsError, load_weights, save_weights


def test_shipped_weights_load_and_are_small() -> None:
    m = SegNet()
    meta = load_weights(m, DEFAULT_WEIGHTS)
    assert meta["arch"] == "SegNet"
    assert DEFAULT_WEIGHTS.stat().st_size <= 5 * 1024 * 1024
    assert count_parameters(m) < 1_000_000
    with torch.inference_mode():
        out = m.eval()(torch.zeros(1, 4, 120, 212))
    assert out.shape == (1, 3, 120, 212)


def _saved(tmp_path: Path) -> Path:
    p = tmp_path / "w.safetensors"
    save_weights(SegNet(), p, {"arch": "SegNet"})
    return p


def test_tampered_tensor_bytes_are_refused(tmp_path: Path) -> None:
    p = _saved(tmp_path)
    raw = bytearray(p.read_bytes())
    raw[-100] ^= 0xFF  # a weight byte near the end of the data section
    p.write_bytes(bytes(raw))
    with pytest.raises(WeightsError, match="digest does not match"):
        load_weights(SegNet(), p)


def test_corrupt_file_is_refused(tmp_path: Path) -> None:
    p = _saved(tmp_path)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(WeightsError, match="not a readable safetensors file"):
        load_weights(SegNet(), p)


def test_mismatched_network_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "small.safetensors"
    save_weights(SegNet(width=8), p)
    with pytest.raises(WeightsError, match="shape"):
        load_weights(SegNet(), p)


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="file not found"):
        load_weights(SegNet(), tmp_path / "nope.safetensors")


def test_error_is_one_line(tmp_path: Path) -> None:
    p = tmp_path / "junk.safetensors"
    p.write_bytes(b"\x00" * 64)
    with pytest.raises(WeightsError) as ei:
        load_weights(SegNet(), p)
    assert "\n" not in str(ei.value)
