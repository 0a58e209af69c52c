"""Read recordings made by :class:`~vista_rt.recording.writer.Recorder`, cut-off ones included.

A recording cut off by a crash or ``kill -9`` opens like a finished one: the episode that was
running has ``complete == False`` and no ``result``, and each stream is as long as its shortest
array (arrays of one stream are published one after another, so they can differ by a flush).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr

from vista_rt.recording.store import decode
from vista_rt.recording.writer import FORMAT, STREAM_ATTR


class RecordingError(ValueError):
    """The path is not a (readable) vista-rt recording; the message says what is wrong."""


# zarr warns about a killed writer's leftover temporary files (``*.partial``) when listing groups
_LEFTOVER_WARNING = ".*not recognized as a component of a Zarr hierarchy.*"


def open_group_checked(path: Path, what: str) -> zarr.Group:
    """``zarr.open_group(path, mode="r")`` with one clear line when that fails."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{what} not found: {path}")
    if not path.is_dir():
        raise RecordingError(f"{path} is a file, not a {what} (expected a zarr v3 directory)")
    if not (path / "zarr.json").is_file():
        raise RecordingError(f"{path} is not a zarr v3 group (no zarr.json); is it a {what}?")
    try:
        node = zarr.open(store=str(path), mode="r")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}/zarr.json is corrupt ({exc})") from exc
    except Exception as exc:  # zarr raises many types for bad metadata; all mean "unreadable"
        raise RecordingError(f"{path} is not a readable zarr group ({type(exc).__name__}: {exc})") from exc
    if not isinstance(node, zarr.Group):
        raise RecordingError(f"{path} is a zarr array, not a {what}")
    return node


@dataclass
class Stream:
    """One stream of one episode. ``stream["field"]`` reads a field (decoded) as numpy."""

    name: str
    group: zarr.Group
    kind: str
    fields: tuple[str, ...]
    length: int
    records: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return self.length

    @property
    def t(self) -> npt.NDArray[np.float64]:
        if self.kind == "events":
            return np.array([r.get("t", np.nan) for r in self.records], dtype=np.float64)
        return self["t"].astype(np.float64)

    def zarr_array(self, name: str) -> zarr.Array[Any]:
        if self.kind != "arrays" or (name != "t" and name not in self.fields):
            raise KeyError(f"stream {self.name!r} has no array {name!r} (fields: {', '.join(self.fields)})")
        try:
            arr = self.group[name]
        except KeyError:
            raise KeyError(f"stream {self.name!r}: array {name!r} was declared but never written") from None
        if not isinstance(arr, zarr.Array):
            raise KeyError(f"stream {self.name!r}: {name!r} is not an array")
        return arr

    def __getitem__(self, name: str) -> npt.NDArray[Any]:
        if self.kind == "events":
            if name != "t" and name not in self.fields:
                raise KeyError(f"stream {self.name!r} has no field {name!r} (fields: {', '.join(self.fields)})")
            return np.array([r.get(name) for r in self.records])
        if self.length == 0 and name in (*self.fields, "t"):
            try:
                arr = self.zarr_array(name)
                return np.zeros((0, *arr.shape[1:]), arr.dtype)
            except KeyError:
                return np.zeros((0,))
        arr = self.zarr_array(name)
        try:
            values = np.asarray(arr[: self.length])
        except Exception as exc:
            raise RecordingError(f"{self.name}/{name}: chunk data unreadable ({type(exc).__name__}: {exc})") from exc
        return decode(values, arr.attrs.asdict())

    def arrays(self) -> dict[str, npt.NDArray[Any]]:
        """Every field plus ``t``, read into memory."""
        return {name: self[name] for name in ("t", *self.fields)}


@dataclass
class Episode:
    index: int
    attrs: dict[str, Any]
    streams: dict[str, Stream]

    @property
    def meta(self) -> dict[str, Any]:
        return dict(self.attrs.get("meta") or {})

    @property
    def result(self) -> dict[str, Any] | None:
        r = self.attrs.get("result")
        return dict(r) if isinstance(r, Mapping) else None

    @property
    def complete(self) -> bool:
        return bool(self.attrs.get("complete", False))

    def stream(self, name: str) -> Stream:
        s = self.streams.get(name)
        if s is None:
            raise KeyError(f"episode {self.index} has no stream {name!r} (streams: {', '.join(sorted(self.streams))})")
        return s

    @property
    def safety_events(self) -> list[dict[str, Any]]:
        s = self.streams.get("safety")
        return list(s.records) if s is not None else []


@dataclass
class Recording:
    path: Path
    attrs: dict[str, Any]
    episodes: list[Episode]

    @property
    def config(self) -> dict[str, Any]:
        return dict(self.attrs.get("config") or {})

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.attrs.get("provenance") or {})

    @property
    def closed(self) -> bool:
        """False when the writer never closed the recording (crash, kill)."""
        return "closed_at" in self.attrs

    def episode(self, index: int) -> Episode:
        for ep in self.episodes:
            if ep.index == index:
                return ep
        raise KeyError(f"{self.path} has no episode {index} (episodes: {[e.index for e in self.episodes]})")


def _streams(group: zarr.Group, prefix: str = "") -> Iterator[tuple[str, zarr.Group]]:
    for name, child in sorted(group.groups(), key=lambda kv: kv[0]):
        full = f"{prefix}{name}"
        if STREAM_ATTR in child.attrs:
            yield full, child
        else:
            yield from _streams(child, full + "/")


def _read_stream(name: str, g: zarr.Group) -> Stream:
    info = g.attrs[STREAM_ATTR]
    if not isinstance(info, Mapping):
        raise RecordingError(f"stream {name}: bad {STREAM_ATTR} attribute {info!r}")
    kind = str(info.get("kind", "arrays"))
    declared = info.get("fields", ())
    if not isinstance(declared, list | tuple):
        raise RecordingError(f"stream {name}: bad field list {declared!r}")
    fields = tuple(str(f) for f in declared)
    if kind == "events":
        records = g.attrs.get("records") or []
        if not isinstance(records, list):
            raise RecordingError(f"stream {name}: 'records' attribute is not a list")
        return Stream(name, g, kind, fields, len(records), [dict(r) for r in records if isinstance(r, Mapping)])
    lengths = []
    for f in ("t", *fields):
        arr = g.get(f)
        lengths.append(arr.shape[0] if isinstance(arr, zarr.Array) else 0)
    return Stream(name, g, kind, fields, min(lengths) if lengths else 0)


def open_recording(path: Path | str) -> Recording:
    """Open a recording directory read-only. Raises :class:`RecordingError` with one line if it is not one."""
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_LEFTOVER_WARNING)
        root = open_group_checked(path, "recording")
        attrs = root.attrs.asdict()
        if attrs.get("format") != FORMAT:
            raise RecordingError(
                f"{path} is a zarr group but not a vista-rt recording (format attribute {attrs.get('format')!r}, "
                f"expected {FORMAT!r})"
            )
        episodes: list[Episode] = []
        try:
            episodes_group = root.get("episodes")
            children = list(episodes_group.groups()) if isinstance(episodes_group, zarr.Group) else []
        except Exception as exc:
            raise RecordingError(f"{path}/episodes: unreadable ({type(exc).__name__}: {exc})") from exc
        for name, g in children:
            if not name.isdigit():
                continue
            try:
                streams = {n: _read_stream(n, sg) for n, sg in _streams(g)}
                ep_attrs = g.attrs.asdict()
            except RecordingError:
                raise
            except Exception as exc:
                raise RecordingError(f"{path}/episodes/{name}: unreadable ({type(exc).__name__}: {exc})") from exc
            index = ep_attrs.get("index", int(name))
            episodes.append(Episode(index if isinstance(index, int) else int(name), ep_attrs, streams))
        episodes.sort(key=lambda e: e.index)
        return Recording(path, attrs, episodes)
