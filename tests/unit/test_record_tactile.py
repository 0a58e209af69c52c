"""The tactile pad through the runtime and into the dataset: camera task, rings, recorder, and
``data/tactile`` aligned to the command ticks like the camera images."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (the tasks do)

import zarr

from vista_rt.config import Config
from vista_rt.record import (
    RecordOptions,
    array_attrs,
    camera_geometry,
    convert_options,
    episode_arrays,
    open_demonstrations,
    record_demonstrations,
)
from vista_rt.recording import open_recording
from vista_rt.recording.reader import Episode

# short episodes (the expert has not reached the object yet): the layout is what is tested
SHORT = {"task": {"time_limit_s": 1.0}, "logging": {"level": "warning"}}


def _config(tmp: Path, tactile: bool, **extra: object) -> Config:
    hal = {"cameras": {"tactile": {"backend": "sim", "width": 32, "height": 48}}} if tactile else {}
    return Config.model_validate({**SHORT, "hal": hal, "recorder": {"out_dir": str(tmp)}, **extra})


def test_the_runtime_records_the_tactile_stream_and_episode_arrays_align_it(tmp_path: Path) -> None:
    from vista_rt.app import run_episodes

    cfg = _config(tmp_path / "runs", tactile=True, policy={"name": "expert"})
    summary = asyncio.run(run_episodes(cfg))
    rec = open_recording(summary.recording)
    ep = rec.episode(0)
    assert {"camera/global", "camera/wrist", "camera/tactile"} <= set(ep.streams)
    stream = ep.stream("camera/tactile")
    assert stream["color"].shape[1:] == (48, 32, 3) and stream["color"].dtype == np.uint8
    assert len(stream) >= 15  # 20 Hz over a 1 s episode
    assert np.all(np.diff(stream["seq"]) >= 1)

    conv = convert_options(cfg, points=64, wrist_points=32, images=False)
    out = episode_arrays(ep, camera_geometry(cfg), conv)
    T = out["timestamp"].shape[0]
    assert out["tactile"].shape == (T, 48, 32, 3) and out["tactile"].dtype == np.uint8
    assert "img_wrist" not in out  # --no-images leaves the camera images out, not the tactile pad
    # row t holds the newest tactile frame at or before the command tick, like the camera images
    idx = np.searchsorted(stream.t, out["timestamp"], side="right") - 1
    assert np.all(idx >= 0)
    assert np.array_equal(out["tactile"], stream["color"][idx])
    # a recording without a tactile stream has no tactile key
    plain = Episode(ep.index, ep.attrs, {k: v for k, v in ep.streams.items() if k != "camera/tactile"})
    assert "tactile" not in episode_arrays(plain, camera_geometry(cfg), conv)


def test_record_writes_data_tactile_when_the_pad_is_configured(tmp_path: Path) -> None:
    cfg = _config(tmp_path / "unused", tactile=True)
    conv = convert_options(cfg, points=64, wrist_points=32, images=False)
    out = tmp_path / "ds"
    summary = record_demonstrations(
        cfg, RecordOptions(out=out, episodes=1, progress=False, convert=conv), accept=lambda r: True
    )
    assert summary.kept == 1
    ds = open_demonstrations(out)
    assert "tactile" in ds.keys and "img_global" not in ds.keys
    data = zarr.open_group(str(out), mode="r")["data"]
    assert isinstance(data, zarr.Group)
    tactile, state = data["tactile"], data["state"]
    assert isinstance(tactile, zarr.Array) and isinstance(state, zarr.Array)
    assert tactile.shape == (state.shape[0], 48, 32, 3) and tactile.dtype == np.uint8
    assert tactile.attrs.asdict()["columns"] == array_attrs(conv)["tactile"]["columns"]
    assert ds.attrs["config"]["hal"]["cameras"]["tactile"]["width"] == 32


def test_no_tactile_pad_no_data_tactile(tmp_path: Path) -> None:
    cfg = _config(tmp_path / "unused", tactile=False)
    conv = convert_options(cfg, points=64, wrist_points=32, images=False)
    out = tmp_path / "ds"
    record_demonstrations(cfg, RecordOptions(out=out, episodes=1, progress=False, convert=conv), accept=lambda r: True)
    assert "tactile" not in open_demonstrations(out).keys
