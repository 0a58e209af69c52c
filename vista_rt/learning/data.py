"""Demonstrations for training: the recorded zarr dataset (``vista-rt record`` layout, see
:mod:`vista_rt.record`) read into memory, split by episode, and cut into training sequences.

Sequence sampling (DP3 convention, ``To = n_obs_steps``, ``H = horizon``, ``Tv`` = perception
horizon): every row ``k`` of an episode is an anchor, the newest observation of one sample.

* observations: rows ``k - To + 1 .. k``; rows before the episode start repeat its first row;
* VDF and contact confidence: rows ``k - Tv + 1 .. k`` (oldest first), first row repeated;
* actions: rows ``k - To + 1 .. k - To + H`` (index ``To - 1`` is the action of tick ``k``).
  Outside the episode the TCP pose and the absolute gripper width repeat the nearest row
  (edge padding: the arm holds), while the relative gripper increment is **zero** (nothing is
  commanded; repeating the last increment would teach the gripper to keep closing).

Every row is an anchor, so an episode shorter than the horizon still yields samples (DP3's
sampler yields none for episodes shorter than ``H - n_action_steps + 1``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import structlog

from vista_rt.policy.variants import VariantSpec

if TYPE_CHECKING:
    import torch

    from vista_rt.learning.normaliser import FieldStats

log = structlog.get_logger(__name__)

POSE_COLUMNS = (0, 1, 2, 3, 4, 5)


class DatasetError(ValueError):
    """A dataset that cannot train the requested policy (one line naming the problem)."""


@dataclass
class Demonstrations:
    """The first ``K`` episodes of a dataset, the keys a variant reads, in memory."""

    path: Path
    task: str
    arrays: dict[str, npt.NDArray[Any]]
    episode_ends: npt.NDArray[np.int64]  # exclusive end row of each loaded episode
    attrs: dict[str, Any] = field(default_factory=dict)
    available: int = 0  # episodes in the dataset

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.size)

    def bounds(self, episode: int) -> tuple[int, int]:
        start = int(self.episode_ends[episode - 1]) if episode else 0
        return start, int(self.episode_ends[episode])

    def rows(self, episodes: Sequence[int]) -> npt.NDArray[np.intp]:
        parts = [np.arange(*self.bounds(e)) for e in episodes]
        return np.concatenate(parts).astype(np.intp) if parts else np.zeros(0, dtype=np.intp)

    def content_hash(self) -> str:
        """sha256 of the loaded rows and episode ends (what the policy was trained on)."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.episode_ends).tobytes())
        for key in sorted(self.arrays):
            a = np.ascontiguousarray(self.arrays[key])
            h.update(key.encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        return "sha256:" + h.hexdigest()

    def convert_options(self) -> dict[str, Any]:
        """How the dataset's clouds were made (``vista_rt.record.ConvertOptions`` fields)."""
        rec = self.attrs.get("record", {})
        keys = ("points", "wrist_points", "color", "crop_lo", "crop_hi", "wrist_crop_lo", "wrist_crop_hi")
        return {k: rec[k] for k in keys if isinstance(rec, dict) and k in rec}


def load_demonstrations(
    path: Path | str,
    spec: VariantSpec,
    *,
    demos: int | None = None,
    task: str | None = None,
    at_most: int | None = None,
) -> Demonstrations:
    """Open ``path`` (checked by :func:`vista_rt.record.open_demonstrations`), check it suits
    ``spec`` and ``task``, and read the first ``demos`` episodes of the keys the variant reads
    (``demos`` None: all of them, or the first ``at_most``). Raises :class:`DatasetError`."""
    from vista_rt.record import open_demonstrations
    from vista_rt.recording import RecordingError

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path} does not exist")
    try:
        ds = open_demonstrations(path)
    except RecordingError as exc:
        raise DatasetError(" ".join(str(exc).split())) from exc
    ds_task = str(ds.attrs.get("task", ""))
    if task is not None and ds_task != task:
        raise DatasetError(f"dataset {path} holds {ds_task or 'an unnamed task'} demonstrations, not {task}")
    keys = (*spec.obs_keys(), "action")
    missing = [k for k in keys if k not in ds.keys]
    if missing:
        raise DatasetError(
            f"variant {spec.name} needs data/{', data/'.join(missing)}, which dataset {path} lacks "
            f"(it has {', '.join(ds.keys)})"
        )
    if demos is not None and not 1 <= demos <= ds.n_episodes:
        raise DatasetError(f"--demos {demos}: dataset {path} has {ds.n_episodes} episodes")
    if demos is not None:
        k = demos
    else:
        k = ds.n_episodes if at_most is None else min(at_most, ds.n_episodes)
        if at_most is not None and ds.n_episodes < at_most:
            log.warning("train.fewer_demos", dataset=str(path), episodes=ds.n_episodes, default=at_most)
    ends = ds.episode_ends[:k].astype(np.int64)
    n = int(ends[-1])
    arrays: dict[str, npt.NDArray[Any]] = {}
    for key in keys:
        arr = ds.array(key)
        arrays[key] = np.asarray(arr[:n])
    _check_shapes(path, arrays, spec)
    return Demonstrations(path, ds_task, arrays, ends, ds.attrs, ds.n_episodes)


def _check_shapes(path: Path, arrays: dict[str, npt.NDArray[Any]], spec: VariantSpec) -> None:
    expect = {"point_cloud": 3, "wrist_point_cloud": 3, "state": 2, "action": 2, "vdf": 3, "c_t": 1, "tactile": 4}
    for key, a in arrays.items():
        if a.ndim != expect.get(key, a.ndim):
            raise DatasetError(f"dataset {path}: data/{key} has shape {a.shape}, expected {expect[key]} dimensions")
    if arrays["state"].shape[1] != 7:
        raise DatasetError(f"dataset {path}: data/state has {arrays['state'].shape[1]} columns, expected 7")
    for key in ("point_cloud", "wrist_point_cloud"):
        if key in arrays and arrays[key].shape[-1] not in (3, 6):
            raise DatasetError(f"dataset {path}: data/{key} has {arrays[key].shape[-1]} channels, expected 3 or 6")
    if "vdf" in arrays and arrays["vdf"].shape[-1] != 4:
        raise DatasetError(f"dataset {path}: data/vdf has {arrays['vdf'].shape[-1]} channels, expected 4")
    if "tactile" in arrays and (arrays["tactile"].shape[-1] != 3 or arrays["tactile"].dtype != np.uint8):
        raise DatasetError(f"dataset {path}: data/tactile must be uint8 (T, H, W, 3), got {arrays['tactile'].shape}")


def split_episodes(n: int, val_ratio: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, validation) episode indices, drawn by ``seed``; at least one training episode,
    at least one validation episode when ``val_ratio > 0`` and there are two or more."""
    if not 0 <= val_ratio < 1:
        raise ValueError(f"val_ratio must be in [0, 1), got {val_ratio}")
    if n < 1:
        raise ValueError("no episodes to split")
    n_val = 0 if val_ratio == 0 or n < 2 else min(n - 1, max(1, round(n * val_ratio)))
    perm = np.random.default_rng(seed).permutation(n)
    return sorted(int(i) for i in perm[n_val:]), sorted(int(i) for i in perm[:n_val])


class SequenceSampler:
    """Training sequences of some episodes of ``demos`` (see the module docstring)."""

    def __init__(
        self,
        demos: Demonstrations,
        episodes: Sequence[int],
        spec: VariantSpec,
        *,
        horizon: int,
        n_obs_steps: int,
        vdf_horizon: int,
        cloud_channels: int = 3,
    ) -> None:
        if horizon < n_obs_steps:
            raise ValueError(f"horizon {horizon} is shorter than n_obs_steps {n_obs_steps}")
        self.demos = demos
        self.spec = spec
        self.episodes = list(episodes)
        self.horizon = horizon
        self.n_obs_steps = n_obs_steps
        self.vdf_horizon = vdf_horizon
        self.cloud_channels = cloud_channels
        obs, act, inside, vdf = [], [], [], []
        for e in self.episodes:
            start, end = demos.bounds(e)
            k = np.arange(start, end)[:, None]
            obs.append(np.clip(k - n_obs_steps + 1 + np.arange(n_obs_steps), start, end - 1))
            raw = k - n_obs_steps + 1 + np.arange(horizon)
            act.append(np.clip(raw, start, end - 1))
            inside.append((raw >= start) & (raw < end))
            vdf.append(np.clip(k - vdf_horizon + 1 + np.arange(vdf_horizon), start, end - 1))
        self.obs_rows = _stack(obs, n_obs_steps)
        self.action_rows = _stack(act, horizon)
        self.action_inside = np.concatenate(inside) if inside else np.zeros((0, horizon), dtype=bool)
        self.vdf_rows = _stack(vdf, vdf_horizon)
        self.action_columns = [*POSE_COLUMNS, spec.gripper_column]

    def __len__(self) -> int:
        return int(self.obs_rows.shape[0])

    def sample(self, indices: Sequence[int] | npt.NDArray[np.intp]) -> dict[str, npt.NDArray[Any]]:
        """The samples at ``indices`` as numpy arrays in the model's observation layout."""
        idx = np.asarray(indices, dtype=np.intp)
        a = self.demos.arrays
        o = self.obs_rows[idx]
        out: dict[str, npt.NDArray[Any]] = {
            "point_cloud": a["point_cloud"][o][..., : self.cloud_channels],
            "state": a["state"][o],
        }
        if self.spec.wrist_cloud:
            out["wrist_point_cloud"] = a["wrist_point_cloud"][o][..., : self.cloud_channels]
        if self.spec.deformation != "none":
            v = self.vdf_rows[idx]
            out["vdf"] = a["vdf"][v]
            out["c_t"] = a["c_t"][v]
        if self.spec.tactile:
            out["tactile"] = np.moveaxis(a["tactile"][o], -1, -3).astype(np.float32) / np.float32(255.0)
        action = a["action"][self.action_rows[idx]][..., self.action_columns].astype(np.float32)
        if self.spec.gripper_action == "relative":
            action[..., -1] *= self.action_inside[idx]
        out["action"] = action
        return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}

    def torch_batch(
        self, indices: Sequence[int] | npt.NDArray[np.intp], device: torch.device | str
    ) -> dict[str, torch.Tensor]:
        import torch

        return {k: torch.from_numpy(v).to(device) for k, v in self.sample(indices).items()}


def _stack(parts: list[npt.NDArray[Any]], width: int) -> npt.NDArray[np.intp]:
    if not parts:
        return np.zeros((0, width), dtype=np.intp)
    return np.concatenate(parts).astype(np.intp)


def fit_stats(
    demos: Demonstrations, episodes: Sequence[int], spec: VariantSpec, cloud_channels: int
) -> dict[str, FieldStats]:
    """The normaliser's statistics over the rows of ``episodes`` (the training split)."""
    from vista_rt.learning.normaliser import (
        ACTION_FLOOR_ABSOLUTE,
        ACTION_FLOOR_RELATIVE,
        STATE_FLOOR,
        VDF_FLOOR,
        cloud_stats,
        minmax_stats,
        symmetric_stats,
    )

    rows = demos.rows(episodes)
    if rows.size == 0:
        raise ValueError("no training rows to fit the normaliser on")
    a = demos.arrays
    floor = ACTION_FLOOR_RELATIVE if spec.gripper_action == "relative" else ACTION_FLOOR_ABSOLUTE
    stats = {
        "action": minmax_stats(a["action"][rows][:, [*POSE_COLUMNS, spec.gripper_column]], floor),
        "state": minmax_stats(a["state"][rows], STATE_FLOOR),
        "point_cloud": cloud_stats(a["point_cloud"][rows][..., :cloud_channels]),
    }
    if spec.wrist_cloud:
        stats["wrist_point_cloud"] = cloud_stats(a["wrist_point_cloud"][rows][..., :cloud_channels])
    if spec.deformation != "none":
        stats["vdf"] = symmetric_stats(a["vdf"][rows], VDF_FLOOR)
    return stats
