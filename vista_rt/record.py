"""``vista-rt record``: expert demonstrations as a 3D Diffusion Policy dataset (zarr v3).

The task's scripted expert runs seeded episodes (``S``, ``S+1``, ...) with the run recorder on;
each finished episode that the expert completed successfully is converted into dataset rows
and its raw recording deleted, until ``--episodes`` demonstrations are kept (at most
``--max-attempts`` episodes are run). Failed episodes are skipped and listed with their reasons.

Layout (``zarr.open_group(path)``; every ``data/*`` array has one row per control tick of every
kept episode, concatenated; ``meta/episode_ends`` holds each episode's exclusive end row)::

    data/point_cloud        float32 (T, P, 6)  global camera, base frame: x, y, z (m), r, g, b (0-1);
                                               cropped to the workspace box, FPS-sampled to P points
                                               (P = --points, 1024; (T, P, 3) with --no-color)
    data/wrist_point_cloud  float32 (T, Pw, 6) wrist camera, gripper-root frame G, cropped to a box
                                               around the fingers, FPS-sampled (Pw = --wrist-points, 512)
    data/state              float32 (T, 7)     measured TCP pose [x, y, z, rx, ry, rz] + gripper width (m)
    data/action             float32 (T, 8)     see ACTION_COLUMNS: absolute TCP target (6), absolute gripper
                                               width target (m), relative gripper increment (m)
    data/vdf                float32 (T, N, 4)  visual deformation field [dxL, dzL, dxR, dzR] (m)
    data/c_t                float32 (T,)       contact confidence
    data/energy             float32 (T,)       deformation energy E_spatial (m)
    data/timestamp          float64 (T,)       runtime clock (s) of the command tick
    data/img_global         uint8 (T, H, W, 3) RGB (optional: --no-images leaves both image keys out)
    data/img_wrist          uint8 (T, Hw, Ww, 3)
    data/tactile            uint8 (T, Ht, Wt, 3) visuo-tactile pad image (hw.sim.tactile), only when the
                                               recording has a tactile stream (hal.cameras.tactile set);
                                               kept with --no-images too (the tdf-dm policy reads it)
    meta/episode_ends       int64 (E,)

Row ``t`` pairs the observation the policy had at command tick ``t`` (the newest arm, gripper,
perception and camera records at or before it) with the command sent at that tick. Gripper
actions: ``gripper_width`` is the width the gripper is driven to after the tick (the last
command's target; it holds between commands), ``gripper_increment`` is what the runtime
superposed onto the measured width at that tick (after the safety guard's clamp; 0 when no
command was sent), so ``gripper_width[t] == state_width[t] + gripper_increment[t]`` wherever the
increment is non-zero. Pad ``gripper_increment`` with zeros past an episode's end (attrs
``padding``); a relative policy trains on column 7, an absolute one on column 6.

Root attributes: ``format`` ("vista-rt/dataset"), ``layout`` ("dp3"), ``task``, ``variants``,
``config`` (effective), ``seeds`` (kept), ``failed`` ([{seed, reason}]), ``episodes``
(per-episode seed, variant, rows, reason), ``record`` (these options), ``provenance``
(versions, git commit) and the column layout of each key.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import structlog

from vista_rt.argtypes import positive_int
from vista_rt.evaluation import add_task_arguments

if TYPE_CHECKING:
    from vista_rt.config import Config
    from vista_rt.console import Console
    from vista_rt.recording import Dataset
    from vista_rt.recording.reader import Episode as RecordedEpisode
    from vista_rt.runtime.service import EpisodeResult

log = structlog.get_logger(__name__)

LAYOUT = "dp3"
STATE_COLUMNS = ("tcp_x", "tcp_y", "tcp_z", "tcp_rx", "tcp_ry", "tcp_rz", "gripper_width")
ACTION_COLUMNS = (
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_rx",
    "tcp_ry",
    "tcp_rz",
    "gripper_width",  # absolute width target (m)
    "gripper_increment",  # relative increment onto the measured width (m)
)
ACTION_ABS_GRIPPER = ACTION_COLUMNS.index("gripper_width")
ACTION_REL_GRIPPER = ACTION_COLUMNS.index("gripper_increment")
CLOUD_COLUMNS = ("x", "y", "z", "r", "g", "b")
REQUIRED_KEYS = ("point_cloud", "state", "action", "vdf", "c_t")
TACTILE_ROLE = "tactile"  # camera role of the visuo-tactile pad; its images become data/tactile
EXIT_OK = 0
EXIT_TASK_FAILED = 1
EXIT_USAGE = 2
EXIT_HAL = 3
_ROT_NOTE = "rotation vectors made continuous along each episode (vista_rt.record.continuous_rotvec)"
_TABLE_MARGIN = 0.004  # m above the table top where the global crop starts


# --------------------------------------------------------------------------- geometry and options


@dataclass(frozen=True)
class CameraGeometry:
    K: npt.NDArray[np.float64]  # 3x3
    T_parent_cam: npt.NDArray[np.float64]  # 4x4, OpenCV optical frame -> parent
    parent: str  # "base" or "gripper_root"


@dataclass(frozen=True)
class ConvertOptions:
    """How recorded frames become dataset rows."""

    points: int = 1024
    wrist_points: int = 512
    color: bool = True
    images: bool = True
    crop_lo: tuple[float, float, float] = (-0.30, -0.55, 0.004)  # base frame (m)
    crop_hi: tuple[float, float, float] = (0.30, -0.10, 0.45)
    wrist_crop_lo: tuple[float, float, float] = (-0.0625, -0.005, -0.04)  # gripper-root frame G (m)
    wrist_crop_hi: tuple[float, float, float] = (0.0625, 0.11, 0.04)

    def __post_init__(self) -> None:
        if self.points < 1 or self.wrist_points < 1:
            raise ValueError(f"points per cloud must be >= 1, got {self.points} and {self.wrist_points}")
        boxes = (("crop", self.crop_lo, self.crop_hi), ("wrist crop", self.wrist_crop_lo, self.wrist_crop_hi))
        for name, lo, hi in boxes:
            if any(a >= b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{name} box: min {lo} must be below max {hi} on every axis")


def convert_options(cfg: Config, **overrides: Any) -> ConvertOptions:
    """Crop boxes from the config: the safety workspace above the table for the global cloud,
    the fingers' reach (full opening + 2 cm, finger length + 3 cm) for the wrist cloud."""
    from hw.config import SimGripperConfig

    ws = cfg.safety.workspace
    table = cfg.hal.sim.table_height if cfg.hal.is_sim else 0.0
    g = cfg.hal.gripper
    finger = g.finger.length if isinstance(g, SimGripperConfig) else 0.08
    half = g.width_max / 2 + 0.02
    base: dict[str, Any] = {
        "crop_lo": (ws.min[0], ws.min[1], max(ws.min[2], table + _TABLE_MARGIN)),
        "crop_hi": tuple(ws.max),
        "wrist_crop_lo": (-half, -0.005, -0.04),
        "wrist_crop_hi": (half, finger + 0.03, 0.04),
    }
    base.update(overrides)
    return ConvertOptions(**base)


def camera_geometry(cfg: Config) -> dict[str, CameraGeometry]:
    """Intrinsics and extrinsics of the configured simulated cameras (devices built, not opened)."""
    from hw.registry import BuildContext, build_hal
    from vista_rt.runtime.clock import LockstepClock
    from vista_rt.tasks.base import get_task

    if not cfg.hal.is_sim:
        raise ValueError("camera_geometry() builds simulated cameras; real cameras report theirs once opened")
    ctx = BuildContext(config=cfg.hal, clock=LockstepClock(), lockstep=True, seed=cfg.seed)
    ctx.shared["sim_elements"] = get_task(cfg.task.name).scene_elements(cfg)
    hal = build_hal(ctx)
    try:
        return {
            role: CameraGeometry(cam.intrinsics.matrix(), np.asarray(cam.extrinsics.matrix), cam.extrinsics.parent)
            for role, cam in hal.cameras.items()
        }
    finally:
        world = hal.extras.get("sim_world")
        close = getattr(world, "close", None)
        if callable(close):
            close()


def geometry_from_attrs(attrs: dict[str, Any]) -> dict[str, CameraGeometry] | None:
    """Camera geometry stored in a recording's root attributes (``cameras: {role: {K, T_parent_cam,
    parent}}``), if the recorder wrote it."""
    cams = attrs.get("cameras")
    if not isinstance(cams, dict):
        return None
    try:
        return {
            str(role): CameraGeometry(
                np.asarray(c["K"], dtype=np.float64).reshape(3, 3),
                np.asarray(c["T_parent_cam"], dtype=np.float64).reshape(4, 4),
                str(c["parent"]),
            )
            for role, c in cams.items()
        }
    except (KeyError, TypeError, ValueError):
        return None


# --------------------------------------------------------------------------- conversion


def continuous_rotvec(
    rv: npt.NDArray[np.float64], ref: npt.NDArray[np.float64] | None = None
) -> npt.NDArray[np.float64]:
    """Rotation vectors (T, 3) without jumps: each row is the row's rotation vector or its
    equivalent about the opposite axis (angle 2 pi - theta), whichever is closer to the previous
    row (the first row: to ``ref``). A pose near a half turn (the tool pointing down is
    (pi, 0, 0)) otherwise flips between +pi and -pi from one tick to the next. Policies that
    read the live TCP pose should apply the same with the previous observation as ``ref``."""
    src = np.asarray(rv, dtype=np.float64).reshape(-1, 3)
    out = src.copy()
    prev = np.asarray(ref, dtype=np.float64) if ref is not None else (src[0] if src.shape[0] else np.zeros(3))
    for i in range(src.shape[0]):
        r = src[i]
        theta = float(np.linalg.norm(r))
        if theta > 1e-9:
            alt = r * (1.0 - 2.0 * np.pi / theta)
            if np.linalg.norm(alt - prev) < np.linalg.norm(r - prev):
                r = alt
        out[i] = r
        prev = r
    return out


def _align(stream_t: npt.NDArray[np.float64], rows_t: npt.NDArray[np.float64]) -> npt.NDArray[np.intp]:
    """Index of the newest stream record at or before each row time (-1: none yet)."""
    out: npt.NDArray[np.intp] = np.searchsorted(stream_t, rows_t, side="right").astype(np.intp) - 1
    return out


def _forward_fill(values: npt.NDArray[np.float64], valid: npt.NDArray[np.bool_], first: Any) -> npt.NDArray[np.float64]:
    """Rows where ``valid`` is False take the previous valid row (``first`` before any)."""
    idx = np.where(valid, np.arange(valid.shape[0]), -1)
    np.maximum.accumulate(idx, out=idx)
    out = values.copy()
    out[idx >= 0] = values[idx[idx >= 0]]
    out[idx < 0] = first[idx < 0] if np.ndim(first) == values.ndim else first
    return out


class Backprojector:
    """Depth images of one camera -> point clouds in its parent frame, with per-pixel rays
    precomputed (float32; ~10x faster than back-projecting with a fresh pixel grid per frame)."""

    def __init__(self, geo: CameraGeometry) -> None:
        self.geo = geo
        self.R = np.asarray(geo.T_parent_cam[:3, :3], dtype=np.float32)
        self.t = np.asarray(geo.T_parent_cam[:3, 3], dtype=np.float32)
        self._rays: dict[tuple[int, int], tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]] = {}

    def rays(self, h: int, w: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        r = self._rays.get((h, w))
        if r is None:
            K = self.geo.K
            u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
            v = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
            r = (
                np.broadcast_to(u[None, :], (h, w)).astype(np.float32),
                np.broadcast_to(v[:, None], (h, w)).astype(np.float32),
            )
            self._rays[(h, w)] = r
        return r

    def cloud(
        self,
        depth: npt.NDArray[Any],
        color: npt.NDArray[np.uint8] | None,
        lo: Sequence[float],
        hi: Sequence[float],
        scale: float = 1.0,
    ) -> npt.NDArray[np.float32]:
        """Valid pixels (depth > 0) inside the parent-frame box [lo, hi] as (n, 3) xyz, or
        (n, 6) xyz + rgb in 0-1 when ``color`` is given. ``depth * scale`` is in metres (the
        recorder's uint16 depth is read raw with its unit as ``scale``)."""
        if depth.ndim != 2:
            raise ValueError(f"depth must be a 2-D image, got shape {depth.shape}")
        ru, rv = self.rays(*depth.shape)
        z = np.multiply(depth, np.float32(scale), dtype=np.float32)
        x = ru * z
        y = rv * z
        # whole-image arithmetic, then one gather of the kept pixels
        keep = z > 0
        coords = []
        for axis in range(3):
            r = self.R[axis]
            c = r[0] * x
            c += r[1] * y
            c += r[2] * z
            c += self.t[axis]
            keep &= c >= np.float32(lo[axis])
            keep &= c <= np.float32(hi[axis])
            coords.append(c)
        pts = np.stack([c[keep] for c in coords], axis=1)
        if color is None:
            return pts
        rgb = color[keep].astype(np.float32) * np.float32(1.0 / 255.0)
        out: npt.NDArray[np.float32] = np.concatenate([pts, rgb], axis=1)
        return out


@dataclass
class _CloudStats:
    frames: int = 0  # distinct camera frames turned into clouds
    empty: int = 0  # of which had no point inside the crop box (stored as zeros)


def _raw_depth(stream: Any) -> tuple[npt.NDArray[Any], float]:
    """A camera stream's depth as stored (uint16 in the recorder's unit) and its scale to metres."""
    from vista_rt.recording.store import DEPTH_ENCODING, DEPTH_UNIT_M

    arr = stream.zarr_array("depth")
    attrs = arr.attrs.asdict()
    values = np.asarray(arr[: len(stream)])
    if attrs.get("encoding") == DEPTH_ENCODING:
        return values, float(attrs.get("unit_m", DEPTH_UNIT_M))
    return values, 1.0


def _clouds(
    depth: tuple[npt.NDArray[Any], float],
    color: npt.NDArray[np.uint8],
    frame_idx: npt.NDArray[np.intp],
    geo: CameraGeometry,
    lo: Sequence[float],
    hi: Sequence[float],
    k: int,
    with_color: bool,
    seed: tuple[int, ...],
    stats: _CloudStats,
) -> npt.NDArray[np.float32]:
    from vista_rt.perception.sampling import sample_cloud

    cols = 6 if with_color else 3
    bp = Backprojector(geo)
    out = np.empty((frame_idx.shape[0], k, cols), dtype=np.float32)
    cache: dict[int, npt.NDArray[np.float32]] = {}
    for row, f in enumerate(frame_idx.tolist()):
        cloud = cache.get(f)
        if cloud is None:
            pts = bp.cloud(depth[0][f], color[f] if with_color else None, lo, hi, scale=depth[1])
            stats.frames += 1
            if pts.shape[0] == 0:
                stats.empty += 1
            cloud = sample_cloud(pts, k, seed=np.random.default_rng([*seed, f]))
            cache[f] = cloud
        out[row] = cloud
    return out


def episode_arrays(
    ep: RecordedEpisode,
    geometry: dict[str, CameraGeometry],
    opts: ConvertOptions,
    seed: int = 0,
) -> dict[str, npt.NDArray[Any]]:
    """One recorded episode as dataset rows (one per command tick with a full observation)."""
    from vista_rt.recording import RecordingError

    action, arm, grip, per = (ep.stream(s) for s in ("action", "arm", "gripper", "perception"))
    cams = {role: ep.stream(f"camera/{role}") for role in ("global", "wrist")}
    for role in cams:
        if role not in geometry:
            raise RecordingError(f"no camera geometry for {role!r} (have {sorted(geometry)})")
    tactile = ep.streams.get(f"camera/{TACTILE_ROLE}")  # images only: no geometry needed
    rows_t = action.t
    idx = {
        "arm": _align(arm.t, rows_t),
        "gripper": _align(grip.t, rows_t),
        "perception": _align(per.t, rows_t),
        **{role: _align(s.t, rows_t) for role, s in cams.items()},
    }
    if tactile is not None:
        idx[TACTILE_ROLE] = _align(tactile.t, rows_t)
    ok = np.all(np.stack([i >= 0 for i in idx.values()]), axis=0)
    if not np.any(ok):
        raise RecordingError(f"episode {ep.index}: no command tick has a complete observation")
    sel = np.flatnonzero(ok)
    ix = {k: v[sel] for k, v in idx.items()}
    tcp_pose = arm["tcp_pose"][ix["arm"]]
    width = grip["width"][ix["gripper"]]
    state = np.concatenate([tcp_pose, width[:, None]], axis=1)

    sent_arm = action["sent_arm"][sel].astype(bool)
    target = action["tcp_target"][sel]
    tcp = _forward_fill(target, sent_arm & np.all(np.isfinite(target), axis=1), tcp_pose)
    g_target = action["gripper_target"][sel]
    sent_grip = action["sent_gripper"][sel].astype(bool) & np.isfinite(g_target)
    increment = np.where(sent_grip, g_target - width, 0.0)
    goal = _forward_fill(g_target, sent_grip, width[0])
    tcp[:, 3:] = continuous_rotvec(tcp[:, 3:])
    state[:, 3:6] = continuous_rotvec(state[:, 3:6], ref=tcp[0, 3:])
    act = np.concatenate([tcp, goal[:, None], increment[:, None]], axis=1)

    out: dict[str, npt.NDArray[Any]] = {}
    stats = {"global": _CloudStats(), "wrist": _CloudStats()}
    colors = {role: s["color"] for role, s in cams.items()}
    depths = {role: _raw_depth(s) for role, s in cams.items()}
    out["point_cloud"] = _clouds(
        depths["global"], colors["global"], ix["global"], geometry["global"],
        opts.crop_lo, opts.crop_hi, opts.points, opts.color, (seed, 0), stats["global"],
    )  # fmt: skip
    out["wrist_point_cloud"] = _clouds(
        depths["wrist"], colors["wrist"], ix["wrist"], geometry["wrist"],
        opts.wrist_crop_lo, opts.wrist_crop_hi, opts.wrist_points, opts.color, (seed, 1), stats["wrist"],
    )  # fmt: skip
    out["state"] = state.astype(np.float32)
    out["action"] = act.astype(np.float32)
    out["vdf"] = per["vdf"][ix["perception"]].astype(np.float32)
    out["c_t"] = per["c_t"][ix["perception"]].astype(np.float32)
    out["energy"] = per["energy"][ix["perception"]].astype(np.float32)
    out["timestamp"] = rows_t[sel].astype(np.float64)
    if opts.images:
        out["img_global"] = colors["global"][ix["global"]]
        out["img_wrist"] = colors["wrist"][ix["wrist"]]
    if tactile is not None:
        out["tactile"] = tactile["color"][ix[TACTILE_ROLE]]
    for role, st in stats.items():
        if st.empty:
            log.warning("record.empty_cloud", role=role, episode=ep.index, empty=st.empty, frames=st.frames)
    return out


def array_attrs(opts: ConvertOptions) -> dict[str, dict[str, Any]]:
    """The per-array attributes that document the dataset's columns."""
    cloud_cols = list(CLOUD_COLUMNS if opts.color else CLOUD_COLUMNS[:3])
    return {
        "point_cloud": {
            "columns": cloud_cols,
            "frame": "base",
            "units": "m (xyz), 0-1 (rgb)",
            "crop": {"min": list(opts.crop_lo), "max": list(opts.crop_hi)},
            "sampler": "farthest-point (vista_rt.perception.sampling)",
            "source": "global camera depth + colour",
        },
        "wrist_point_cloud": {
            "columns": cloud_cols,
            "frame": "gripper_root",
            "units": "m (xyz), 0-1 (rgb)",
            "crop": {"min": list(opts.wrist_crop_lo), "max": list(opts.wrist_crop_hi)},
            "sampler": "farthest-point (vista_rt.perception.sampling)",
            "source": "wrist camera depth + colour",
        },
        "state": {"columns": list(STATE_COLUMNS), "units": "m, rad (rotation vector), m", "rotation": _ROT_NOTE},
        "action": {
            "columns": list(ACTION_COLUMNS),
            "units": "m, rad (rotation vector), m, m",
            "rotation": _ROT_NOTE,
            "gripper_absolute_column": ACTION_ABS_GRIPPER,
            "gripper_relative_column": ACTION_REL_GRIPPER,
            "padding": {c: ("zeros" if c == "gripper_increment" else "edge") for c in ACTION_COLUMNS},
            "semantics": "gripper_width = state.gripper_width + gripper_increment where the increment is "
            "non-zero; it holds the last target otherwise",
        },
        "vdf": {"columns": ["dxL", "dzL", "dxR", "dzR"], "units": "m", "frame": "gripper_root"},
        "c_t": {"units": "1", "range": [0.0, 1.0]},
        "energy": {"units": "m"},
        "timestamp": {"units": "s (runtime clock)"},
        "img_global": {"columns": ["r", "g", "b"], "dtype": "uint8"},
        "img_wrist": {"columns": ["r", "g", "b"], "dtype": "uint8"},
        "tactile": {
            "columns": ["r", "g", "b"],
            "dtype": "uint8",
            "source": "tactile pad (hw.sim.tactile): rows along the finger root to tip; both fingers side by side",
        },
    }


# --------------------------------------------------------------------------- recording


@dataclass(frozen=True)
class RecordOptions:
    out: Path
    episodes: int  # demonstrations to keep
    overwrite: bool = False
    max_attempts: int | None = None  # None: 2 * episodes + 2
    progress: bool = True
    convert: ConvertOptions | None = None  # None: convert_options(cfg)

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.max_attempts is not None and self.max_attempts < self.episodes:
            raise ValueError(f"max_attempts ({self.max_attempts}) must be >= episodes ({self.episodes})")

    @property
    def attempts(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 2 * self.episodes + 2


@dataclass
class RecordSummary:
    path: Path
    kept: int = 0
    rows: int = 0
    failed: list[dict[str, Any]] = field(default_factory=list)  # {seed, reason}
    attempts: int = 0
    wall_s: float = 0.0
    run_s: float = 0.0  # of which running episodes
    convert_s: float = 0.0  # of which converting recordings
    sim_s: float = 0.0
    complete: bool = False  # False: interrupted or stopped before the end

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * self.attempts / self.wall_s if self.wall_s > 0 else float("nan")


def prepare_output(out: Path, overwrite: bool) -> tuple[Path, Path | None]:
    """Where to write: ``(path, staging)``. A fresh or empty ``out`` is written directly; an
    existing non-empty one only with ``overwrite``, through a staging directory that replaces it
    at the end (the old dataset stays untouched until then). Raises ValueError / OSError."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    busy = out.is_dir() and any(out.iterdir())
    if busy and not overwrite:
        raise ValueError(f"--out {out} exists and is not empty (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise PermissionError(13, "Permission denied", str(out.parent))
    if busy:
        staging = out.parent / f".{out.name}.new-{os.getpid()}"
        if staging.exists():
            shutil.rmtree(staging)
        return staging, staging
    return out, None


def _finish_staging(staging: Path, out: Path) -> None:
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    out.rename(old)
    staging.rename(out)
    shutil.rmtree(old, ignore_errors=True)


def _record_config(cfg: Config, raw: Path, seed: int, episodes: int) -> Config:
    from vista_rt.tasks.disturbances import with_updates

    return with_updates(
        cfg,
        {
            "seed": seed,
            "episodes": episodes,
            "policy.name": "expert",
            "recorder.enabled": True,
            "recorder.out_dir": str(raw),
            "recorder.cameras": ["global", "wrist", TACTILE_ROLE],  # a role not configured is not recorded
            "recorder.image_every": 1,
        },
    )


def record_demonstrations(
    cfg: Config, opts: RecordOptions, *, accept: Callable[[EpisodeResult], bool] | None = None
) -> RecordSummary:
    """Record demonstrations (see the module docstring); ``accept`` decides which finished
    episodes are kept (default: the successful ones). Validates everything before it runs."""
    import zarr

    from vista_rt.configio import config_tree
    from vista_rt.evaluation import prepare
    from vista_rt.recording import DatasetWriter, RecorderError, RecordingError, open_recording

    os.environ.setdefault("MUJOCO_GL", "egl")
    keep = accept or (lambda r: bool(r.success))
    prep = prepare(cfg)
    task, variants, cfg = prep.task, prep.variants, prep.config
    if cfg.hal.cameras.wrist is None:
        raise ValueError("record needs the wrist camera (hal.cameras.wrist) for the wrist point cloud")
    conv = opts.convert or convert_options(cfg)
    out = Path(opts.out)
    existed = out.exists()
    path, staging = prepare_output(out, opts.overwrite)
    # the recording's own camera geometry wins when the recorder stores it; the sim's otherwise
    geometry = camera_geometry(cfg) if cfg.hal.is_sim else None
    summary = RecordSummary(path=out)
    raw = out.parent / f".{out.name}.raw-{os.getpid()}"
    shutil.rmtree(raw, ignore_errors=True)
    attrs = {
        "layout": LAYOUT,
        "task": task.name,
        "variants": variants,
        "disturbance": cfg.task.disturbance,
        "config": config_tree(cfg),
        "record": {**asdict(conv), "seed": cfg.seed, "episodes": opts.episodes, "max_attempts": opts.attempts},
        "rate_hz": cfg.runtime.rate_hz,
        "state_columns": list(STATE_COLUMNS),
        "action_columns": list(ACTION_COLUMNS),
        "cameras": {
            r: {"K": g.K.tolist(), "T_parent_cam": g.T_parent_cam.tolist(), "parent": g.parent}
            for r, g in (geometry or {}).items()
        },
    }
    writer = DatasetWriter(path, attrs)
    episodes_meta: list[dict[str, Any]] = []
    kept_seeds: list[int] = []
    bar = _progress(opts.episodes, f"record {task.name}", opts.progress)
    wall0 = time.perf_counter()
    round_dir: dict[str, Path] = {}

    def describe() -> None:
        # after the writer's last commit: each commit rewrites an array's metadata from its own copy
        data = zarr.open_group(path, mode="r+")["data"]
        if isinstance(data, zarr.Group):
            for key, a in array_attrs(conv).items():
                node = data.get(key)
                if isinstance(node, zarr.Array):
                    node.attrs.update(a)

    def on_result(r: EpisodeResult) -> None:
        t0 = time.perf_counter()
        summary.attempts += 1
        summary.sim_s += r.sim_time_s
        rec_dirs = [p for p in round_dir["path"].iterdir() if p.is_dir()]
        if len(rec_dirs) != 1:
            raise RecorderError(f"expected one recording in {round_dir['path']}, found {len(rec_dirs)}")
        variant = r.info.get("variant", variants[0] if len(variants) == 1 else "-")
        arrays: dict[str, npt.NDArray[Any]] | None = None
        reason = r.reason
        if keep(r):
            rec = open_recording(rec_dirs[0])
            geo = geometry_from_attrs(rec.attrs) or geometry
            if geo is None:
                raise RecorderError(f"{rec.path} has no camera geometry (attribute 'cameras') and the HAL is not sim")
            try:
                arrays = episode_arrays(rec.episode(r.index), geo, conv, seed=r.seed)
            except (KeyError, RecordingError) as exc:  # e.g. a camera that never delivered a frame
                reason = f"recording unusable: {str(exc).strip(chr(34))}"
        if arrays is not None:
            writer.add_episode(**arrays)
            n = int(next(iter(arrays.values())).shape[0])
            summary.kept += 1
            summary.rows += n
            kept_seeds.append(r.seed)
            episodes_meta.append(
                {"seed": r.seed, "variant": variant, "rows": n, "success": r.success, "reason": r.reason}
            )
            if bar is not None:
                bar.update(1)
        else:
            summary.failed.append({"seed": r.seed, "variant": variant, "reason": reason})
            log.info("record.skipped", seed=r.seed, variant=variant, reason=reason)
        writer.root.attrs.update({"seeds": kept_seeds, "failed": summary.failed, "episodes": episodes_meta})
        shutil.rmtree(rec_dirs[0] / "episodes" / f"{r.index:04d}", ignore_errors=True)
        if bar is not None:
            bar.set_postfix(failed=len(summary.failed))
        summary.convert_s += time.perf_counter() - t0

    try:
        seed, k = cfg.seed, 0
        while summary.kept < opts.episodes and summary.attempts < opts.attempts:
            n = min(opts.episodes - summary.kept, opts.attempts - summary.attempts)
            round_dir["path"] = raw / f"round-{k}"
            round_dir["path"].mkdir(parents=True)
            asyncio.run(_run_round(_record_config(cfg, round_dir["path"], seed, n), on_result, prep.run_kwargs))
            shutil.rmtree(round_dir["path"], ignore_errors=True)
            seed, k = seed + n, k + 1
        summary.complete = True
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        if summary.kept:
            describe()
        shutil.rmtree(raw, ignore_errors=True)
        summary.wall_s = time.perf_counter() - wall0
        summary.run_s = summary.wall_s - summary.convert_s
        _settle_output(summary, path, staging, out, keep_dir=existed and staging is None)
    return summary


async def _run_round(cfg: Config, on_result: Callable[[EpisodeResult], None], kwargs: dict[str, Any]) -> None:
    from vista_rt.app import run_episodes

    await run_episodes(cfg, on_result=on_result, **kwargs)


def _settle_output(summary: RecordSummary, path: Path, staging: Path | None, out: Path, keep_dir: bool) -> None:
    """Put the dataset in place; never lose a kept demonstration nor an old dataset."""
    if summary.kept == 0:
        # an empty dataset helps no one (and would block a rerun); a directory the user made stays
        if keep_dir:
            for child in path.iterdir():
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        else:
            shutil.rmtree(path, ignore_errors=True)
        return
    if staging is None:
        return
    if summary.complete:
        _finish_staging(staging, out)
    else:
        summary.path = staging  # interrupted: the old dataset stays; the new partial one is kept beside it
        log.warning("record.partial_dataset", path=str(staging), kept=summary.kept, old=str(out))


def _progress(total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="demo", file=sys.stderr, disable=None, dynamic_ncols=True)


# --------------------------------------------------------------------------- reading back


def open_demonstrations(path: Path | str) -> Dataset:
    """Open a recorded dataset and check DP3's layout (keys, row counts, action columns); raises
    :class:`vista_rt.recording.RecordingError` with one line when something is wrong."""
    from vista_rt.recording import RecordingError, open_dataset

    ds = open_dataset(path)
    missing = [k for k in REQUIRED_KEYS if k not in ds.keys]
    if missing:
        raise RecordingError(f"{path}: not a demonstrations dataset, data/ lacks {', '.join(missing)}")
    ends = ds.episode_ends
    if ends.size == 0:
        raise RecordingError(f"{path}: the dataset has no complete episode")
    if np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise RecordingError(f"{path}: meta/episode_ends is not strictly increasing: {ends.tolist()}")
    cols = ds.attrs.get("action_columns", ds.array("action").attrs.asdict().get("columns"))
    if cols != list(ACTION_COLUMNS):
        raise RecordingError(f"{path}: data/action columns are {cols}, expected {list(ACTION_COLUMNS)}")
    shape = ds.array("action").shape
    if len(shape) != 2 or shape[1] != len(ACTION_COLUMNS):
        raise RecordingError(f"{path}: data/action has shape {shape}, expected (T, {len(ACTION_COLUMNS)})")
    return ds


# --------------------------------------------------------------------------- CLI


def add_record_parser(subparsers: Any, **parser_kwargs: Any) -> argparse.ArgumentParser:
    """Add the ``record`` command to an argparse subparsers object (extra kwargs go to add_parser)."""
    text = "record expert demonstrations into a 3D Diffusion Policy dataset (zarr)"
    p: argparse.ArgumentParser = subparsers.add_parser("record", help=text, description=text, **parser_kwargs)
    add_task_arguments(p)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="dataset directory to create")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--points", type=positive_int, default=1024, metavar="P", help="global cloud size (default 1024)")
    p.add_argument("--wrist-points", type=positive_int, default=512, metavar="P", help="wrist cloud (default 512)")
    p.add_argument("--no-color", action="store_true", help="point clouds with xyz only (T, P, 3)")
    p.add_argument("--no-images", action="store_true", help="leave the camera images out of the dataset")
    p.add_argument(
        "--max-attempts", type=positive_int, metavar="N", help="episodes to run at most (default 2 x episodes + 2)"
    )
    p.add_argument("--disturbance", metavar="D", help="record under a disturbance (task- or camera-level)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def record_config_updates(args: argparse.Namespace) -> dict[str, Any]:
    """The config keys the ``record`` options set (for ``configio.load_config(updates=...)``)."""
    updates: dict[str, Any] = {"policy.name": "expert"}
    if args.task is not None:
        updates["task.name"] = args.task
    if args.objects is not None:
        updates["task.variants"] = list(args.objects)
    if args.seed is not None:
        updates["seed"] = args.seed
    if getattr(args, "disturbance", None) is not None:
        updates["task.disturbance"] = args.disturbance
    return updates


def cmd_record(args: argparse.Namespace, cfg: Config, console: Console) -> int:
    """``vista-rt record``: 0 with all demonstrations recorded, 1 when the expert failed too
    often to reach ``--episodes`` (the ones kept are written), 2 bad input, 3 hardware error."""
    from hw.errors import HalConfigError, HalError
    from vista_rt.configio import ConfigError
    from vista_rt.recording import RecorderError

    episodes = args.episodes if args.episodes is not None else cfg.episodes
    try:
        conv = convert_options(
            cfg, points=args.points, wrist_points=args.wrist_points, color=not args.no_color, images=not args.no_images
        )
        opts = RecordOptions(
            out=args.out,
            episodes=episodes,
            overwrite=args.overwrite,
            max_attempts=args.max_attempts,
            progress=not args.no_progress,
            convert=conv,
        )
        summary = record_demonstrations(cfg, opts)
    except HalConfigError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    except HalError as exc:
        console.error(f"hardware: {exc}")
        return EXIT_HAL
    except ConfigError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    except RecorderError as exc:
        console.error(f"recording: {exc}")
        return EXIT_USAGE
    except (ValueError, OSError) as exc:
        console.error(_one_line(exc))
        return EXIT_USAGE
    for f in summary.failed:
        console.line(f"  skipped seed {f['seed']} ({f['variant']}): {f['reason']}")
    console.line(
        f"{summary.kept}/{episodes} demonstrations of {cfg.task.name} ({summary.rows} rows) -> {summary.path}; "
        f"{len(summary.failed)} failed episodes skipped; {summary.attempts} episodes in {summary.wall_s:.1f} s "
        f"({summary.episodes_per_min:.1f} episodes/min, conversion {summary.convert_s:.1f} s)"
    )
    if summary.kept == 0:
        console.error(f"the expert succeeded in none of {summary.attempts} episodes; no dataset was written")
        return EXIT_TASK_FAILED
    if summary.kept < episodes:
        console.error(f"only {summary.kept} of {episodes} demonstrations after {summary.attempts} episodes")
        return EXIT_TASK_FAILED
    return EXIT_OK


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.strerror or exc}: {exc.filename}"
    return " ".join(str(exc).split()) or type(exc).__name__
