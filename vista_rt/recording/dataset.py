"""Demonstration datasets in 3D Diffusion Policy's zarr layout (written with zarr v3)::

    zarr.json                  attrs: format "vista-rt/dataset", created_at, provenance, + caller's attrs
    data/<key>                 (sum T_i, ...) every episode's rows concatenated along axis 0
                               (DP3 reads point_cloud (T, N, 3|6) float32, state (T, D), action (T, A))
    meta/episode_ends          int64 (n_episodes,): exclusive end row of each episode

:meth:`DatasetWriter.add_episode` writes the episode's rows into every ``data/<key>`` array,
publishes their shapes, and appends to ``meta/episode_ends`` last: a reader that trusts
``episode_ends`` (as DP3's replay buffer does) never sees a half-written episode, even after a
kill. Floating-point keys named ``depth`` or ``*_depth`` are stored as uint16 0.1 mm (see
:mod:`vista_rt.recording.store`); :class:`Dataset` decodes them.
"""

from __future__ import annotations

import datetime as dt
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import numpy.typing as npt
import zarr

from vista_rt.recording.reader import _LEFTOVER_WARNING, RecordingError, open_group_checked
from vista_rt.recording.store import DATASET_CHUNK_BYTES, AppendArray, decode
from vista_rt.recording.writer import RecorderError, to_json
from vista_rt.versions import provenance

DATASET_FORMAT = "vista-rt/dataset"
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class DatasetWriter:
    """Append episodes to a new dataset at ``path`` (which must not exist, unless ``overwrite``)."""

    def __init__(self, path: Path, attrs: Mapping[str, Any] | None = None, *, overwrite: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite and (not self.path.is_dir() or any(self.path.iterdir())):
            raise RecorderError(f"dataset {self.path} already exists (pass overwrite=True to replace it)")
        meta = {
            "format": DATASET_FORMAT,
            "format_version": 1,
            "created_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
            "provenance": provenance(),
            **{k: to_json(v) for k, v in (attrs or {}).items()},
        }
        try:
            self.root = zarr.open_group(self.path, mode="w", attributes=meta)
        except OSError as exc:
            raise RecorderError(f"cannot create dataset {self.path}: {exc}") from exc
        self._data = self.root.create_group("data")
        self._meta = self.root.create_group("meta")
        self._ends = AppendArray(self._meta, "episode_ends", (), np.int64, target_chunk_bytes=DATASET_CHUNK_BYTES)
        self._arrays: dict[str, AppendArray] = {}
        self.n_rows = 0
        self.n_episodes = 0
        self._closed = False

    def add_episode(self, **arrays: npt.ArrayLike) -> int:
        """Append one episode (every key with the same number of rows T >= 1); returns its index."""
        if self._closed:
            raise RecorderError(f"dataset {self.path} is closed")
        if not arrays:
            raise RecorderError("add_episode() needs at least one array")
        values = {k: np.asarray(v) for k, v in arrays.items()}
        lengths = {k: (v.shape[0] if v.ndim else 0) for k, v in values.items()}
        n = next(iter(lengths.values()))
        if n < 1 or any(length != n for length in lengths.values()):
            raise RecorderError(f"episode arrays must share a length T >= 1 along axis 0, got {lengths}")
        if not self._arrays:
            for k, v in values.items():
                if not _KEY_RE.match(k):
                    raise RecorderError(f"dataset key {k!r}: expected a Python-style name")
                self._arrays[k] = AppendArray(
                    self._data, k, v.shape[1:], v.dtype, target_chunk_bytes=DATASET_CHUNK_BYTES
                )
        if values.keys() != self._arrays.keys():
            raise RecorderError(f"episode keys {sorted(values)} differ from the dataset's {sorted(self._arrays)}")
        for k, v in values.items():
            arr = self._arrays[k]
            if v.shape[1:] != arr.row_shape:
                raise RecorderError(f"key {k!r}: rows of shape {v.shape[1:]}, the dataset has {arr.row_shape}")
            arr.write(v)
        for arr in self._arrays.values():
            arr.commit()
        self.n_rows += n
        self._ends.write(np.array([self.n_rows], dtype=np.int64))
        self._ends.commit()
        self.n_episodes += 1
        return self.n_episodes - 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.root.attrs.update({"n_episodes": self.n_episodes, "n_rows": self.n_rows})

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class Dataset:
    """A dataset opened read-only; rows beyond ``episode_ends[-1]`` (a cut-off write) are ignored."""

    def __init__(self, path: Path, root: zarr.Group) -> None:
        self.path = path
        self.root = root
        self.attrs = root.attrs.asdict()
        data, meta = root.get("data"), root.get("meta")
        if not isinstance(data, zarr.Group) or not isinstance(meta, zarr.Group):
            raise RecordingError(f"{path} has no data/ and meta/ groups (expected 3D Diffusion Policy's layout)")
        ends = meta.get("episode_ends")
        if not isinstance(ends, zarr.Array):
            raise RecordingError(f"{path} has no meta/episode_ends array")
        self.episode_ends: npt.NDArray[np.int64] = np.asarray(ends[:], dtype=np.int64)
        self.n_rows = int(self.episode_ends[-1]) if self.episode_ends.size else 0
        self._data = data
        self.keys = tuple(sorted(name for name, _ in data.arrays()))
        for k in self.keys:
            arr = self.array(k)
            if arr.shape[0] < self.n_rows:
                raise RecordingError(f"{path}: data/{k} has {arr.shape[0]} rows, episode_ends needs {self.n_rows}")

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.size)

    def array(self, key: str) -> zarr.Array[Any]:
        arr = self._data.get(key)
        if not isinstance(arr, zarr.Array):
            raise KeyError(f"dataset has no data/{key} (keys: {', '.join(self.keys)})")
        return arr

    def episode_slice(self, index: int) -> slice:
        if not 0 <= index < self.n_episodes:
            raise IndexError(f"episode {index} out of range (the dataset has {self.n_episodes})")
        start = int(self.episode_ends[index - 1]) if index else 0
        return slice(start, int(self.episode_ends[index]))

    def __getitem__(self, key: str) -> npt.NDArray[Any]:
        """Every complete episode's rows of ``key``, decoded."""
        arr = self.array(key)
        return decode(np.asarray(arr[: self.n_rows]), arr.attrs.asdict())

    def episode(self, index: int) -> dict[str, npt.NDArray[Any]]:
        sl = self.episode_slice(index)
        out = {}
        for k in self.keys:
            arr = self.array(k)
            out[k] = decode(np.asarray(arr[sl]), arr.attrs.asdict())
        return out


def open_dataset(path: Path | str) -> Dataset:
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_LEFTOVER_WARNING)
        root = open_group_checked(path, "dataset")
        return Dataset(path, root)
