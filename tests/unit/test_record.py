"""``vista-rt record``: expert demonstrations round-trip through plain zarr in DP3's layout."""

from __future__ import annotations

import argparse
import io
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (the tasks do)

import zarr

from vista_rt.config import Config
from vista_rt.console import Console
from vista_rt.perception.pointcloud import backproject, crop
from vista_rt.record import (
    ACTION_COLUMNS,
    Backprojector,
    CameraGeometry,
    RecordOptions,
    RecordSummary,
    add_record_parser,
    camera_geometry,
    cmd_record,
    continuous_rotvec,
    convert_options,
    geometry_from_attrs,
    open_demonstrations,
    record_config_updates,
    record_demonstrations,
)
from vista_rt.recording import RecordingError
from vista_rt.runtime.service import EpisodeResult
from vista_rt.tasks.disturbances import with_updates

SEED = 20
POINTS, WRIST_POINTS = 1024, 512


@dataclass
class Recorded:
    path: Path
    summary: RecordSummary
    cfg: Config


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    """Two successful demonstrations; the first episode (seed SEED) is also rejected, so the
    filter is exercised whatever the expert's success rate."""
    cfg = Config.model_validate({"seed": SEED})
    path = tmp_path_factory.mktemp("ds") / "grasp"

    def accept(r: EpisodeResult) -> bool:
        return r.seed != SEED and r.success

    summary = record_demonstrations(cfg, RecordOptions(out=path, episodes=2, progress=False), accept=accept)
    return Recorded(path, summary, cfg)


# ----------------------------------------------------------------------------- round trip


@pytest.mark.slow
def test_dataset_opens_with_plain_zarr_in_dp3_layout(recorded: Recorded) -> None:
    s = recorded.summary
    assert (s.kept, s.complete) == (2, True)
    assert s.attempts == 2 + len(s.failed) and s.failed[0]["seed"] == SEED
    assert all(f["reason"] for f in s.failed)
    kept_seeds = sorted(set(range(SEED, SEED + s.attempts)) - {f["seed"] for f in s.failed})
    root = zarr.open_group(str(recorded.path), mode="r")
    data, meta = root["data"], root["meta"]
    ends = np.asarray(meta["episode_ends"][:])
    assert ends.dtype == np.int64 and ends.shape == (2,) and 0 < ends[0] < ends[1]
    t = int(ends[-1])
    assert t == s.rows
    expected = {
        "point_cloud": ((t, POINTS, 6), np.float32),
        "wrist_point_cloud": ((t, WRIST_POINTS, 6), np.float32),
        "state": ((t, 7), np.float32),
        "action": ((t, 8), np.float32),
        "vdf": ((t, recorded.cfg.perception.n_points, 4), np.float32),
        "c_t": ((t,), np.float32),
        "energy": ((t,), np.float32),
        "timestamp": ((t,), np.float64),
        "img_global": ((t, 240, 320, 3), np.uint8),
        "img_wrist": ((t, 240, 424, 3), np.uint8),
    }
    for key, (shape, dtype) in expected.items():
        arr = data[key]
        assert arr.shape == shape, key
        assert arr.dtype == dtype, key
    attrs = root.attrs.asdict()
    assert attrs["format"] == "vista-rt/dataset" and attrs["layout"] == "dp3" and attrs["task"] == "grasping"
    assert attrs["seeds"] == kept_seeds  # seeds S, S+1, ... in order; the kept ones listed
    assert attrs["failed"][0]["seed"] == SEED
    assert [e["seed"] for e in attrs["episodes"]] == kept_seeds
    assert all(e["success"] for e in attrs["episodes"])
    assert [e["rows"] for e in attrs["episodes"]] == [int(ends[0]), int(ends[1] - ends[0])]
    assert attrs["config"]["seed"] == SEED and attrs["config"]["task"]["name"] == "grasping"
    assert "numpy" in attrs["provenance"]["packages"] and "zarr" in attrs["provenance"]["packages"]
    assert attrs["action_columns"] == list(ACTION_COLUMNS)
    action_attrs = data["action"].attrs.asdict()
    assert action_attrs["columns"] == list(ACTION_COLUMNS)
    assert action_attrs["padding"]["gripper_increment"] == "zeros"
    assert data["point_cloud"].attrs.asdict()["frame"] == "base"
    assert data["wrist_point_cloud"].attrs.asdict()["frame"] == "gripper_root"
    ds = open_demonstrations(recorded.path)
    assert ds.n_episodes == 2 and ds.episode_slice(1) == slice(int(ends[0]), t)
    stored = geometry_from_attrs(ds.attrs)  # the camera geometry travels with the dataset
    assert stored is not None
    for role, geo in camera_geometry(recorded.cfg).items():
        np.testing.assert_allclose(stored[role].K, geo.K)
        np.testing.assert_allclose(stored[role].T_parent_cam, geo.T_parent_cam)
        assert stored[role].parent == geo.parent


@pytest.mark.slow
def test_absolute_and_relative_gripper_actions_agree(recorded: Recorded) -> None:
    root = zarr.open_group(str(recorded.path), mode="r")
    action = np.asarray(root["data/action"][:], dtype=np.float64)
    state = np.asarray(root["data/state"][:], dtype=np.float64)
    ends = np.asarray(root["meta/episode_ends"][:])
    width, target, inc = state[:, 6], action[:, 6], action[:, 7]
    sent = inc != 0
    assert sent.sum() > 10  # the expert closes by increments
    # where a command was sent, the absolute target is the measured width plus the increment
    np.testing.assert_allclose(target[sent], width[sent] + inc[sent], atol=2e-6)
    # the guard clamps each increment; between commands the absolute target holds
    assert np.abs(inc).max() <= recorded.cfg.safety.max_gripper_increment + 1e-6
    start = 0
    for end in ends:
        seg = slice(start, int(end))
        t, s = target[seg], sent[seg]
        holds = ~s[1:]
        np.testing.assert_allclose(t[1:][holds], t[:-1][holds], atol=1e-7)
        start = int(end)
    # the measured opening follows the increments: after a command of >= 1 mm sent before
    # contact, the next measured width moved in the increment's direction
    c_t = np.asarray(root["data/c_t"][:])
    last = np.zeros(len(inc), dtype=bool)
    last[ends - 1] = True
    free = (np.abs(inc) >= 1e-3) & (c_t < 0.1) & ~last
    moved = np.sign(np.diff(width, append=width[-1]))[free] == np.sign(inc[free])
    assert free.sum() > 5 and moved.mean() > 0.8
    # the arm target is absolute and near the measured pose; rotations have no +-pi jumps
    assert np.abs(action[:, :3] - state[:, :3]).max() < 0.05
    for a_seg, s_seg in zip(np.split(action, ends[:-1]), np.split(state, ends[:-1]), strict=True):
        assert np.abs(np.diff(a_seg[:, 3:6], axis=0)).max() < 0.3
        assert np.abs(np.diff(s_seg[:, 3:6], axis=0)).max() < 0.3
        assert np.abs(a_seg[:, 3:6] - s_seg[:, 3:6]).max() < 0.3  # same hemisphere in state and action


@pytest.mark.slow
def test_point_clouds_are_cropped_sampled_and_coloured(recorded: Recorded) -> None:
    root = zarr.open_group(str(recorded.path), mode="r")
    opts = convert_options(recorded.cfg)
    pc = np.asarray(root["data/point_cloud"][::10])
    wr = np.asarray(root["data/wrist_point_cloud"][::10])
    for cloud, lo, hi in ((pc, opts.crop_lo, opts.crop_hi), (wr, opts.wrist_crop_lo, opts.wrist_crop_hi)):
        xyz = cloud[..., :3]
        assert np.all(xyz >= np.asarray(lo, np.float32) - 1e-6) and np.all(xyz <= np.asarray(hi, np.float32) + 1e-6)
        assert np.all((cloud[..., 3:] >= 0) & (cloud[..., 3:] <= 1))
        assert np.any(np.abs(xyz).sum(axis=2) > 0, axis=1).all()  # no empty (all-zero) cloud
        # FPS: no point twice in a frame (the clouds have more points than samples)
        frame = cloud[0, :, :3]
        assert np.unique(frame, axis=0).shape[0] == frame.shape[0]
    c = np.asarray(root["data/c_t"][:])
    assert np.all((c >= 0) & (c <= 1))
    for seg in np.split(c, np.asarray(root["meta/episode_ends"][:-1])):
        assert seg.max() > 0.5  # every kept demonstration made contact


def test_backprojector_matches_the_reference_backprojection() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 0.9, (24, 32)).astype(np.float32)
    depth[rng.random((24, 32)) < 0.2] = 0.0
    color = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, -0.6, 0.8], [0, -0.8, -0.6]]
    T[:3, 3] = [0.0, -0.7, 0.5]
    lo, hi = (-0.2, -0.6, 0.05), (0.2, -0.1, 0.4)
    ref = crop(backproject(depth, K, T), lo, hi)
    got = Backprojector(CameraGeometry(K, T, "base")).cloud(depth, color, lo, hi)
    assert got.shape == (ref.shape[0], 6) and ref.shape[0] > 20
    np.testing.assert_allclose(got[:, :3], ref, atol=1e-5)


def test_continuous_rotvec_removes_half_turn_flips() -> None:
    rv = np.array([[np.pi, 0, 0], [-3.14, 0.001, 0], [3.141, 0.0, 0.002], [-3.1415, 0, 0]])
    out = continuous_rotvec(rv)
    assert np.abs(np.diff(out, axis=0)).max() < 0.01
    from hw.interp import rotvec_to_matrix

    for a, b in zip(rv, out, strict=True):  # each row is still the same rotation
        np.testing.assert_allclose(rotvec_to_matrix(a), rotvec_to_matrix(b), atol=1e-9)


def test_camera_geometry_of_the_sim_cameras() -> None:
    geo = camera_geometry(Config())
    assert set(geo) == {"global", "wrist"}
    assert geo["global"].parent == "base" and geo["wrist"].parent == "gripper_root"
    assert geo["global"].K[0, 0] > 0 and geo["wrist"].T_parent_cam.shape == (4, 4)


# ----------------------------------------------------------------------------- CLI and bad input


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="vista-rt")
    sub = parser.add_subparsers(dest="command")
    add_record_parser(sub)
    return parser.parse_args(["record", *argv])


def run_cli(argv: list[str], base: dict[str, Any] | None = None) -> tuple[int, str, str]:
    """What ``vista-rt record ARGV`` does once the lead wires it."""
    args = parse([*argv, "--no-progress"])
    cfg = with_updates(Config.model_validate(base or {}), record_config_updates(args))
    out, err = io.StringIO(), io.StringIO()
    code = cmd_record(args, cfg, Console(out=out, err=err))
    return code, out.getvalue(), err.getvalue()


def test_existing_dataset_is_not_touched_without_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("earlier demonstrations")
    code, _, err = run_cli(["--out", str(out), "--episodes", "1"])
    assert code == 2 and "exists and is not empty (pass --overwrite" in err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--objects", "no-such-object"], "has no variant 'no-such-object'"),
        (["--disturbance", "wobble"], "has no disturbance 'wobble'"),
    ],
)
def test_bad_selection_is_exit_2_before_anything_is_created(tmp_path: Path, argv: list[str], message: str) -> None:
    code, _, err = run_cli(["--out", str(tmp_path / "ds"), "--episodes", "1", *argv])
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ds").exists()


def test_out_that_is_a_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "ds"
    f.write_text("x")
    code, _, err = run_cli(["--out", str(f), "--episodes", "1"])
    assert code == 2 and "is not a directory" in err


def test_episodes_must_be_positive() -> None:
    with pytest.raises(SystemExit) as exc:
        parse(["--out", "x", "--episodes", "0"])
    assert exc.value.code == 2
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        RecordOptions(out=Path("x"), episodes=0)


@pytest.mark.slow
def test_overwrite_replaces_a_dataset_only_when_the_new_one_is_complete(tmp_path: Path, recorded: Recorded) -> None:
    out = tmp_path / "ds"
    shutil.copytree(recorded.path, out)
    argv = ["--out", str(out), "--episodes", "1", "--seed", "3", "--overwrite", "--max-attempts", "3"]
    code, stdout, err = run_cli([*argv, "--no-images", "--points", "128", "--wrist-points", "64"])
    if code == 0:
        ds = open_demonstrations(out)
        assert ds.n_episodes == 1 and "img_global" not in ds.keys
        assert ds.attrs["seeds"][0] >= 3
    else:  # the expert failed three times: the old dataset must still be there, whole
        assert code == 1, err
        assert open_demonstrations(out).n_episodes == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging or raw leftovers
    assert "demonstrations of grasping" in stdout


@pytest.mark.slow
def test_an_interrupted_recording_keeps_the_demonstrations_already_converted(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    seen: list[int] = []

    def accept(r: EpisodeResult) -> bool:
        seen.append(r.seed)
        if len(seen) == 2:
            raise KeyboardInterrupt  # Ctrl-C while the second episode is being stored
        return True

    cfg = Config.model_validate({"seed": 7, "task": {"time_limit_s": 1.5}})  # short episodes: kept anyway
    conv = convert_options(cfg, points=64, wrist_points=32, images=False)
    with pytest.raises(KeyboardInterrupt):
        record_demonstrations(cfg, RecordOptions(out=out, episodes=3, progress=False, convert=conv), accept=accept)
    ds = open_demonstrations(out)  # valid, with the one episode stored before the interruption
    assert ds.n_episodes == 1 and ds.attrs["seeds"] == [7]
    assert ds["point_cloud"].shape == (int(ds.episode_ends[0]), 64, 6)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # the raw recording is gone


def test_corrupt_datasets_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="not found"):
        open_demonstrations(tmp_path / "missing")
    plain = tmp_path / "plain"
    plain.mkdir()
    with pytest.raises(RecordingError, match="not a zarr v3 group"):
        open_demonstrations(plain)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "zarr.json").write_text("{not json")
    with pytest.raises(RecordingError, match="corrupt"):
        open_demonstrations(broken)
    other = tmp_path / "other"
    g = zarr.open_group(str(other), mode="w")
    g.create_group("data").create_array("state", shape=(3, 7), dtype="float32")
    g.create_group("meta").create_array("episode_ends", shape=(1,), dtype="int64")[:] = 3
    with pytest.raises(RecordingError, match="lacks point_cloud, action, vdf, c_t"):
        open_demonstrations(other)
