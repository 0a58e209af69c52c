"""The zarr recorder: incremental writes, plain-zarr readability, kill -9 tolerance, datasets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from vista_rt.config import Config
from vista_rt.configio import config_tree, validate_config
from vista_rt.recording import (
    DEPTH_UNIT_M,
    DatasetWriter,
    Recorder,
    RecorderError,
    RecordingError,
    open_dataset,
    open_recording,
)
from vista_rt.recording.store import AppendArray, encode_depth

ROOT = Path(__file__).resolve().parents[2]


def arm_record(i: int) -> dict[str, Any]:
    return {
        "tcp_pose": np.arange(6, dtype=np.float64) + i,
        "joints": np.full(6, -i, dtype=np.float64),
        "safety_mode": np.array(1, dtype=np.int32),
        "connected": np.array(True),
    }


def make_recorder(tmp_path: Path, **kw: Any) -> Recorder:
    return Recorder(tmp_path / "runs", {"task": "grasping", "seed": 11, "config": Config()}, **kw)


# ----------------------------------------------------------------------------- layout and plain zarr


def test_run_directory_attrs_and_plain_zarr_layout(tmp_path: Path) -> None:
    with make_recorder(tmp_path) as rec:
        assert rec.path.parent == tmp_path / "runs"
        assert rec.path.name.endswith("-grasping") and rec.path.name[:8].isdigit()
        ep = rec.start_episode(0, {"seed": 11})
        color = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
        for i in range(30):
            ep.append("arm", 0.05 * i, **arm_record(i))
            ep.append("camera/global", 0.05 * i, color=color, depth=np.full((24, 32), 0.5, np.float32))
            ep.append("perception", 0.05 * i, vdf=np.full((16, 4), i, np.float32), energy=0.001 * i, c_t=0.5)
        rec.flush()
        # readable while the run is still going, by plain zarr
        g = zarr.open_group(rec.path, mode="r")
        assert g.attrs["format"] == "vista-rt/recording"
        assert g.attrs["seed"] == 11 and g.attrs["task"] == "grasping"
        assert g.attrs["config"] == config_tree(Config())
        assert validate_config(g.attrs["config"]) == Config()
        packages = g.attrs["provenance"]["packages"]
        assert {"numpy", "zarr", "pydantic", "mujoco", "torch"} <= set(packages)
        assert g.attrs["provenance"]["vista_rt"]
        assert "started_at" in g.attrs and "closed_at" not in g.attrs
        epg = g["episodes/0000"]
        assert epg.attrs["complete"] is False and epg.attrs["meta"] == {"seed": 11}
        assert epg["arm/tcp_pose"].shape == (30, 6)
        np.testing.assert_array_equal(epg["arm/tcp_pose"][29], np.arange(6) + 29)
        np.testing.assert_allclose(epg["arm/t"][:], 0.05 * np.arange(30))
        assert epg["arm/connected"].dtype == np.bool_
        assert epg["perception/vdf"].shape == (30, 16, 4) and epg["perception/vdf"].dtype == np.float32
        c = epg["camera/global/color"]
        assert c.shape == (30, 24, 32, 3) and c.dtype == np.uint8 and c.chunks == (1, 24, 32, 3)
        np.testing.assert_array_equal(c[7], color)
        d = epg["camera/global/depth"]
        assert d.dtype == np.uint16 and d.attrs["encoding"] == "depth_uint16" and d.attrs["unit_m"] == DEPTH_UNIT_M
        assert int(d[0, 0, 0]) == 5000  # 0.5 m in 0.1 mm
        codec = c.metadata.codecs[-1]  # bytes -> blosc(zstd)
        assert type(codec).__name__ == "BloscCodec" and codec.cname.value == "zstd"
        ep.end({"success": True, "reason": "lifted"})
    g = zarr.open_group(rec.path, mode="r")
    epg = g["episodes/0000"]
    assert epg.attrs["complete"] is True
    assert epg.attrs["result"] == {"success": True, "reason": "lifted"}
    assert epg.attrs["records"] == {"arm": 30, "camera/global": 30, "perception": 30}
    assert "closed_at" in g.attrs


def test_reader_streams_decode_depth_and_safety_events(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    ep = rec.start_episode(0)
    depth = np.array([[0.1234, np.nan], [0.0, 7.0]], dtype=np.float32)
    ep.append("camera/wrist", 1.0, color=np.zeros((2, 2, 3), np.uint8), depth=depth)
    ep.append("safety", 1.25, level=2, t_action=float("nan"), source="watchdog", reason="camera/wrist stale 0.31 s")
    ep.append("safety", 1.30, level=3, t_action=1.31, source="arm", reason="protective stop")
    ep.end({"success": False})
    rec.close()
    rec.close()  # idempotent
    r = open_recording(rec.path)
    assert r.closed and r.attrs["seed"] == 11
    e = r.episode(0)
    assert e.complete and e.result == {"success": False}
    got = e.stream("camera/wrist")["depth"][0]
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, [[0.1234, 0.0], [0.0, 0.0]], atol=DEPTH_UNIT_M / 2)
    assert e.safety_events == [
        {"t": 1.25, "level": 2, "t_action": None, "source": "watchdog", "reason": "camera/wrist stale 0.31 s"},
        {"t": 1.30, "level": 3, "t_action": 1.31, "source": "arm", "reason": "protective stop"},
    ]
    safety = e.stream("safety")
    np.testing.assert_allclose(safety.t, [1.25, 1.30])
    assert list(safety["source"]) == ["watchdog", "arm"]
    # events are plain zarr attributes too
    g = zarr.open_group(rec.path, mode="r")
    assert g["episodes/0000/safety"].attrs["records"][1]["reason"] == "protective stop"


def test_depth_encoding_is_0p1_mm_with_zero_for_invalid() -> None:
    enc = encode_depth(np.array([0.00004, 0.00026, 1.0, 6.5535, 6.6, -1.0, np.inf, np.nan]))
    assert enc.dtype == np.uint16
    assert enc.tolist() == [0, 3, 10000, 65535, 0, 0, 0, 0]


def test_periodic_flush_without_explicit_flush(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path, flush_interval_s=0.1)
    ep = rec.start_episode(0)
    ep.append("arm", 0.0, **arm_record(0))
    deadline = time.monotonic() + 5.0
    shape = None
    while time.monotonic() < deadline:
        try:
            shape = zarr.open_group(rec.path, mode="r")["episodes/0000/arm/tcp_pose"].shape
        except KeyError:
            shape = None
        if shape == (1, 6):
            break
        time.sleep(0.02)
    assert shape == (1, 6)
    rec.close()


def test_many_small_flushes_across_chunk_boundaries(tmp_path: Path) -> None:
    g = zarr.open_group(tmp_path / "a.zarr", mode="w")
    arr = AppendArray(g, "x", (3,), np.float32, target_chunk_bytes=48)  # 4 rows per chunk
    assert arr.rows_per_chunk == 4
    rows = np.arange(3 * 23, dtype=np.float32).reshape(23, 3)
    for lo, hi in [(0, 1), (1, 2), (2, 7), (7, 8), (8, 16), (16, 23)]:
        arr.write(rows[lo:hi])
        # chunks are on disk but readers still see the old shape until commit()
        assert zarr.open_group(tmp_path / "a.zarr", mode="r")["x"].shape == (lo, 3)
        arr.commit()
        np.testing.assert_array_equal(zarr.open_group(tmp_path / "a.zarr", mode="r")["x"][:], rows[:hi])


def test_append_validation(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    ep = rec.start_episode(0)
    ep.append("arm", 0.0, **arm_record(0))
    with pytest.raises(RecorderError, match=r"field 'tcp_pose': shape \(7,\) differs from the declared \(6,\)"):
        ep.append("arm", 0.1, **(arm_record(1) | {"tcp_pose": np.zeros(7)}))
    with pytest.raises(RecorderError, match=r"fields .* differ from the declared"):
        ep.append("arm", 0.1, tcp_pose=np.zeros(6))
    with pytest.raises(RecorderError, match="stream name 'Camera Wrist'"):
        ep.append("Camera Wrist", 0.0, x=1.0)
    with pytest.raises(RecorderError, match="field name '2x' is not allowed"):
        ep.append("gripper", 0.0, **{"2x": 1.0})
    with pytest.raises(RecorderError, match="episode 0 is still open"):
        rec.start_episode(1)
    ep.end({})
    with pytest.raises(RecorderError, match="append\\(\\) after end\\(\\)"):
        ep.append("arm", 0.2, **arm_record(2))
    with pytest.raises(RecorderError, match="episode 0 was already recorded"):
        rec.start_episode(0)
    rec.end_episode(0, {})  # ending twice is harmless
    rec.close()
    with pytest.raises(RecorderError, match="is closed"):
        rec.start_episode(1)


def test_views_are_copied_and_dtypes_cast(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    ep = rec.start_episode(0)
    buf = np.zeros((2, 6))
    ep.append("arm", 0.0, tcp_pose=buf[0], joints=np.zeros(6, np.float32))  # declares float64 / float32
    buf[0] = 99.0  # the caller reuses its buffer before the flush
    ep.append("arm", 0.1, tcp_pose=buf[1], joints=np.ones(6, np.float64))  # cast to the declared float32
    ep.end({})
    rec.close()
    arm = open_recording(rec.path).episode(0).stream("arm")
    np.testing.assert_array_equal(arm["tcp_pose"], np.zeros((2, 6)))
    assert arm["joints"].dtype == np.float32


def test_queue_bound_drops_large_records_and_says_so(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path, max_pending_bytes=1 << 17, flush_interval_s=1.0)
    ep = rec.start_episode(0)
    frame = np.zeros((64, 64, 3), np.uint8)  # 12 KiB: below the "large" threshold, never dropped
    big = np.zeros((256, 256, 3), np.uint8)  # 192 KiB: over the bound alone
    ep.append("camera/wrist", 0.0, color=big)
    ep.append("camera/global", 0.0, color=frame)
    ep.end({})
    rec.close()
    e = open_recording(rec.path).episode(0)
    assert e.attrs["dropped"] == {"camera/wrist": 1}
    assert len(e.stream("camera/global")) == 1


def test_queue_bound_blocks_instead_when_asked_and_keeps_every_record(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path, max_pending_bytes=1 << 18, on_full="block")
    ep = rec.start_episode(0)
    for i in range(40):  # 40 x 192 KiB through a 256 KiB queue
        ep.append("camera/wrist", float(i), color=np.full((256, 256, 3), i, np.uint8))
    ep.end({})
    rec.close()
    e = open_recording(rec.path).episode(0)
    assert "dropped" not in e.attrs or e.attrs["dropped"] == {}
    np.testing.assert_array_equal(e.stream("camera/wrist")["color"][:, 0, 0, 0], np.arange(40))


def test_for_run_uses_the_recorder_config(tmp_path: Path) -> None:
    cfg = validate_config({"recorder": {"out_dir": str(tmp_path / "out"), "flush_interval_s": 0.25}, "seed": 5})
    rec = Recorder.for_run(cfg)
    assert rec.path.parent == tmp_path / "out" and rec.flush_interval_s == 0.25
    assert rec.on_full == "block"  # lockstep: virtual time can wait for the disk
    rec.close()
    realtime = Recorder.for_run(
        cfg.model_copy(update={"runtime": cfg.runtime.model_copy(update={"time_mode": "realtime"})})
    )
    assert realtime.on_full == "drop"
    realtime.close()
    assert open_recording(rec.path).config == config_tree(cfg)


def test_exact_directory_must_be_new_or_empty(tmp_path: Path) -> None:
    target = tmp_path / "exact"
    Recorder(target, {"task": "t"}, subdir=False).close()
    assert (target / "zarr.json").is_file()
    with pytest.raises(RecorderError, match="exists and is not empty"):
        Recorder(target, {"task": "t"}, subdir=False)
    with pytest.raises(ValueError, match=r"flush_interval_s: got 2"):
        Recorder(tmp_path / "x", {}, flush_interval_s=2)


# ----------------------------------------------------------------------------- kill -9

WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from pathlib import Path
    from vista_rt.recording import Recorder
    rec = Recorder(Path(sys.argv[1]), {"task": "kill-test", "seed": 0}, subdir=False, flush_interval_s=0.2)
    ep = rec.start_episode(0, {"seed": 0})
    i = 0
    t_ready = time.time() + 0.6
    while True:
        now = time.time()
        ep.append("arm", now, tcp_pose=np.arange(6.0) + i, k=np.array(i, np.int64))
        if i % 10 == 0:
            ep.append("camera/wrist", now, color=np.full((120, 160, 3), i % 251, np.uint8),
                      depth=np.full((120, 160), 0.1 + (i % 1000) * 1e-4, np.float32), k=np.array(i, np.int64))
        if t_ready and now > t_ready:
            Path(sys.argv[2]).touch()
            t_ready = 0
        i += 1
        time.sleep(0.005)
    """
)


@pytest.mark.slow
def test_sigkill_mid_episode_leaves_a_readable_store_missing_under_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed"
    ready = tmp_path / "ready"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with open(tmp_path / "writer.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(ready)], stdout=log, stderr=log, env=env)
    try:
        deadline = time.monotonic() + 30.0
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert ready.exists(), (tmp_path / "writer.log").read_text()
        time.sleep(1.3)
        t_kill = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL

    # plain zarr: every array reads completely, every chunk decodes
    g = zarr.open_group(path, mode="r")
    arm = g["episodes/0000/arm"]
    t = arm["t"][:]
    k = arm["k"][:]
    pose = arm["tcp_pose"][:]
    n = min(len(t), len(k), len(pose))
    assert n > 100
    assert t_kill - t[n - 1] < 1.0, f"lost {t_kill - t[n - 1]:.2f} s"
    np.testing.assert_array_equal(k[:n], np.arange(n))  # no gaps, no fill rows
    np.testing.assert_array_equal(pose[:n], np.arange(6.0)[None, :] + np.arange(n)[:, None])
    assert np.all(np.diff(t[:n]) > 0)
    cam = g["episodes/0000/camera/wrist"]
    frames = cam["color"][:]
    kc = cam["k"][:]
    m = min(len(frames), len(kc), cam["depth"].shape[0])
    assert m > 10
    np.testing.assert_array_equal(frames[:m, 0, 0, 0], kc[:m] % 251)
    assert g["episodes/0000"].attrs["complete"] is False

    # the vista-rt reader: a cut-off recording, trimmed to complete rows
    rec = open_recording(path)
    assert not rec.closed
    e = rec.episode(0)
    assert not e.complete and e.result is None
    s = e.stream("arm")
    assert len(s) == n and s["k"][-1] == n - 1
    depth = e.stream("camera/wrist")["depth"]
    np.testing.assert_allclose(depth[:, 0, 0], 0.1 + (e.stream("camera/wrist")["k"] % 1000) * 1e-4, atol=1e-4)


# ----------------------------------------------------------------------------- bad input to the reader


def test_open_recording_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"recording not found: .*nope"):
        open_recording(tmp_path / "nope")
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(RecordingError, match="is a file, not a recording"):
        open_recording(f)
    (tmp_path / "plain").mkdir()
    with pytest.raises(RecordingError, match=r"is not a zarr v3 group \(no zarr.json\)"):
        open_recording(tmp_path / "plain")
    zarr.open_group(tmp_path / "other.zarr", mode="w", attributes={"hello": 1})
    with pytest.raises(RecordingError, match="is a zarr group but not a vista-rt recording"):
        open_recording(tmp_path / "other.zarr")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "zarr.json").write_text('{"zarr_format": 3, "node_type": "gro')
    with pytest.raises(RecordingError, match=r"corrupt|not a readable zarr group"):
        open_recording(corrupt)


def test_corrupt_chunk_is_reported_with_the_stream_and_field(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    ep = rec.start_episode(0)
    for i in range(3):
        ep.append("arm", float(i), **arm_record(i))
    ep.end({})
    rec.close()
    chunk = next((rec.path / "episodes/0000/arm/tcp_pose/c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.write_bytes(b"garbage")
    s = open_recording(rec.path).episode(0).stream("arm")
    with pytest.raises(RecordingError, match="arm/tcp_pose: chunk data unreadable"):
        s["tcp_pose"]


def test_corrupt_episode_metadata_is_reported(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    rec.start_episode(0).end({})
    rec.close()
    (rec.path / "episodes/0000/zarr.json").write_text("{not json")
    with pytest.raises(RecordingError, match=r"unreadable|corrupt"):
        open_recording(rec.path)


# ----------------------------------------------------------------------------- DP3 dataset layout


def test_dataset_in_dp3_layout_opens_with_plain_zarr(tmp_path: Path) -> None:
    path = tmp_path / "demos.zarr"
    rng = np.random.default_rng(1)
    episodes = []
    with DatasetWriter(path, {"task": "grasping", "seeds": [0, 1]}) as ds:
        for n in (5, 7):
            ep = {
                "point_cloud": rng.random((n, 512, 3), dtype=np.float32),
                "state": rng.random((n, 7), dtype=np.float32),
                "action": rng.random((n, 8), dtype=np.float32),
                "vdf": rng.random((n, 16, 4), dtype=np.float32),
                "wrist_depth": np.full((n, 4, 5), 0.25, np.float32),
            }
            episodes.append(ep)
            ds.add_episode(**ep)
        with pytest.raises(RecorderError, match="differ from the dataset's"):
            ds.add_episode(state=np.zeros((3, 7), np.float32))
        with pytest.raises(RecorderError, match="share a length"):
            ds.add_episode(**(episodes[0] | {"state": np.zeros((2, 7), np.float32)}))
    g = zarr.open_group(path, mode="r")
    np.testing.assert_array_equal(g["meta/episode_ends"][:], [5, 12])
    assert g["meta/episode_ends"].dtype == np.int64
    assert g["data/point_cloud"].shape == (12, 512, 3)
    np.testing.assert_array_equal(g["data/state"][5:12], episodes[1]["state"])
    assert g.attrs["task"] == "grasping" and g.attrs["n_episodes"] == 2
    d = open_dataset(path)
    assert d.n_episodes == 2 and d.episode_slice(1) == slice(5, 12)
    np.testing.assert_array_equal(d.episode(0)["action"], episodes[0]["action"])
    np.testing.assert_allclose(d["wrist_depth"], 0.25)
    with pytest.raises(RecordingError, match="no data/ and meta/"):
        open_dataset(_recording(tmp_path))


def _recording(tmp_path: Path) -> Path:
    rec = make_recorder(tmp_path)
    rec.close()
    return rec.path


def test_provenance_is_json(tmp_path: Path) -> None:
    from vista_rt.versions import package_versions, provenance

    p = provenance()
    json.dumps(p)
    assert p["packages"] == package_versions()
    assert p["packages"]["numpy"] == np.__version__
