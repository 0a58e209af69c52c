"""The run recorder: every episode's streams into one zarr v3 group, written in the background.

Layout of a recording (``<out_dir>/<UTC time>-<task>/``)::

    zarr.json                      attrs: format, format_version, task, seed, started_at,
                                   config (effective, as YAML keys), provenance (versions, git)
    episodes/<index:04d>/          attrs: index, meta, started_at, complete, result, ended_at,
                                   records {stream: n}, dropped {stream: n}
        <stream>/                  attrs: vista_rt_stream {kind: "arrays", fields: [...]}
            t                      float64 (T,)   capture time on the runtime clock (s)
            <field>                (T, *shape) as first appended; depth as uint16 0.1 mm
        safety/                    attrs: vista_rt_stream {kind: "events"}, records [{t, ...}]

Streams named with ``/`` (``camera/global``) nest as groups. A stream whose first record has a
string field is an *event* stream: its records are kept as a JSON list in the stream group's
attributes (NaN written as null) and rewritten at each flush; that suits rare records such as
safety events. Other streams are arrays, one per field plus ``t``.

:meth:`EpisodeWriter.append` only queues (and keeps a reference to the arrays it is given: do
not modify them afterwards; views are copied). A writer thread flushes every
``flush_interval_s`` and on :meth:`Recorder.flush`, :meth:`EpisodeWriter.end` and
:meth:`Recorder.close`, which block until their data is on disk (call them off the event loop,
or between episodes). If the process is killed, at most the last ``flush_interval_s`` plus the
duration of one flush is lost, and the group stays readable with plain zarr.
"""

from __future__ import annotations

import atexit
import datetime as dt
import math
import re
import threading
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Literal, Self

import numpy as np
import structlog
import zarr

from vista_rt.recording.store import AppendArray
from vista_rt.versions import provenance

if TYPE_CHECKING:
    from vista_rt.config import Config

log = structlog.get_logger(__name__)

FORMAT = "vista-rt/recording"
FORMAT_VERSION = 1
STREAM_ATTR = "vista_rt_stream"
_STREAM_RE = re.compile(r"^[a-z0-9_]+(/[a-z0-9_]+)*$")
_FIELD_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_BIG_RECORD = 1 << 16  # records at least this large are dropped first when the queue is full

Scalar = float | int | bool | str


class RecorderError(RuntimeError):
    """The recorder was used wrongly, or writing to disk failed."""


def utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _iso(t: dt.datetime) -> str:
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def to_json(value: Any) -> Any:
    """Plain JSON data for zarr attributes (numpy, paths, tuples, pydantic models; NaN -> None)."""
    if hasattr(value, "model_dump"):
        return to_json(value.model_dump(mode="json", by_alias=True))
    if isinstance(value, Mapping):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.generic):
        return to_json(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str | int | bool) or value is None:
        return value
    if isinstance(value, Path | dt.datetime):
        return str(value)
    return repr(value)


@dataclass(slots=True)
class _Spec:
    shape: tuple[int, ...]
    dtype: np.dtype[Any]


@dataclass(slots=True)
class _Stream:
    name: str
    kind: str  # "arrays" | "events"
    specs: dict[str, _Spec]
    pending: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    count: int = 0
    dropped: int = 0
    # writer-thread state
    group: zarr.Group | None = None
    arrays: dict[str, AppendArray] = field(default_factory=dict)
    records: list[dict[str, Any]] = field(default_factory=list)
    records_dirty: bool = False


class EpisodeWriter:
    """Collects one episode's streams; made by :meth:`Recorder.start_episode`."""

    def __init__(self, recorder: Recorder, index: int, meta: Mapping[str, Any]) -> None:
        self.recorder = recorder
        self.index = index
        self.meta = to_json(dict(meta))
        self.started_at = utc_now()
        self._streams: dict[str, _Stream] = {}
        self._ended = False
        # writer-thread state
        self.group: zarr.Group | None = None
        self.result: dict[str, Any] | None = None
        self.result_written = False

    @property
    def name(self) -> str:
        return f"{self.index:04d}"

    @property
    def ended(self) -> bool:
        return self._ended

    # ------------------------------------------------------------------ event-loop side
    def append(self, stream: str, t: float, **fields: np.ndarray[Any, Any] | Scalar | np.generic) -> None:
        """Queue one record of ``stream`` taken at ``t`` (s, runtime clock). Cheap; never touches disk.

        The first record declares the stream's fields, shapes and dtypes; later records must have
        the same fields and shapes (values are cast to the declared dtype).
        """
        if self._ended:
            raise RecorderError(f"episode {self.index} has ended; append() after end() is a bug")
        s = self._streams.get(stream)
        if s is None:
            s = self._declare(stream, fields)
        values: dict[str, Any] = {}
        nbytes = 0
        if s.kind == "events":
            if fields.keys() != s.specs.keys():
                raise RecorderError(self._fields_mismatch(s, fields))
            values = {k: to_json(v) for k, v in fields.items()}
        else:
            specs = s.specs
            if len(fields) != len(specs):
                raise RecorderError(self._fields_mismatch(s, fields))
            for k, v in fields.items():
                spec = specs.get(k)
                if spec is None:
                    raise RecorderError(self._fields_mismatch(s, fields))
                if isinstance(v, np.ndarray):
                    if v.shape != spec.shape:
                        raise RecorderError(
                            f"stream {stream!r} field {k!r}: shape {v.shape} differs from the declared {spec.shape}"
                        )
                    if v.dtype != spec.dtype:
                        v = v.astype(spec.dtype)
                    elif v.base is not None:
                        v = v.copy()  # a view into someone's buffer: it may change before the flush
                    nbytes += v.nbytes
                elif spec.shape:
                    raise RecorderError(f"stream {stream!r} field {k!r}: got a scalar, declared shape {spec.shape}")
                values[k] = v
        self.recorder._enqueue(s, float(t), values, nbytes)

    def _fields_mismatch(self, s: _Stream, fields: Mapping[str, Any]) -> str:
        got, want = sorted(fields), sorted(s.specs)
        return f"stream {s.name!r}: fields {got} differ from the declared {want}"

    def _declare(self, stream: str, fields: Mapping[str, Any]) -> _Stream:
        if not _STREAM_RE.match(stream):
            raise RecorderError(f"stream name {stream!r}: expected lower-case words joined by '/', e.g. 'camera/wrist'")
        if not fields:
            raise RecorderError(f"stream {stream!r}: a record needs at least one field")
        for k in fields:
            if not _FIELD_RE.match(k) or k == "t":
                raise RecorderError(f"stream {stream!r}: field name {k!r} is not allowed ('t' is the timestamp)")
        for other in self._streams:
            if other.startswith(stream + "/") or stream.startswith(other + "/"):
                raise RecorderError(f"stream {stream!r} nests with stream {other!r}; pick names that do not")
        if any(isinstance(v, str) for v in fields.values()):
            s = _Stream(stream, "events", {k: _Spec((), np.dtype(object)) for k in fields})
        else:
            specs: dict[str, _Spec] = {}
            for k, v in fields.items():
                a = np.asarray(v)
                if a.dtype.kind not in "biuf":
                    raise RecorderError(f"stream {stream!r} field {k!r}: dtype {a.dtype} is not a number or bool")
                specs[k] = _Spec(tuple(a.shape), a.dtype)
            s = _Stream(stream, "arrays", specs)
        self._streams[stream] = s
        return s

    def end(self, result: Mapping[str, Any] | None = None) -> None:
        """Write the remaining records and ``result`` into the episode's attributes; blocks until done."""
        if self._ended:
            return
        self._ended = True
        self.recorder._end(self, to_json(dict(result or {})))

    def flush(self) -> None:
        self.recorder.flush()

    def counts(self) -> dict[str, int]:
        return {name: s.count for name, s in self._streams.items()}

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._ended:
            result = {"status": "aborted", "error": repr(exc)} if exc is not None else {}
            self.end(result)


_open_recorders: weakref.WeakSet[Recorder] = weakref.WeakSet()


def _close_all() -> None:
    for rec in list(_open_recorders):
        try:
            rec.close()
        except Exception as exc:
            log.error("recorder.close_at_exit_failed", path=str(rec.path), error=str(exc))


# Close recorders a program forgot to close while zarr can still write: zarr's I/O runs on
# thread pools, which refuse work once the interpreter's threading shutdown has begun (before
# atexit handlers run); threading's own shutdown hooks run before that, newest first.
_register = getattr(threading, "_register_atexit", None)
if callable(_register):
    _register(_close_all)
else:
    atexit.register(_close_all)


class Recorder:
    """One run's recording. ``Recorder(root, run_meta)`` creates ``root/<UTC time>-<task>/``.

    ``run_meta`` should hold ``task``, ``seed`` and ``config`` (a dict or a pydantic model); every
    key lands in the root attributes, next to ``provenance`` (package versions, git commit) and
    ``started_at``. With ``subdir=False`` the recording is written to ``root`` itself, which must
    not exist yet or be empty.

    When more than ``max_pending_bytes`` wait for the writer (the disk cannot keep up),
    ``on_full="drop"`` drops large records (camera frames; counted in the episode's ``dropped``
    attribute) so that a real-time loop never waits, and ``on_full="block"`` makes ``append``
    wait for the writer, which suits lockstep runs (virtual time: waiting only slows the run,
    and the recording stays complete).
    """

    def __init__(
        self,
        root: Path,
        run_meta: Mapping[str, Any],
        *,
        subdir: bool = True,
        flush_interval_s: float = 0.5,
        max_pending_bytes: int = 256 << 20,
        on_full: Literal["drop", "block"] = "drop",
    ) -> None:
        if not (0 < flush_interval_s <= 1.0):
            raise ValueError(f"flush_interval_s: got {flush_interval_s} (expected a number in (0, 1] seconds)")
        if on_full not in ("drop", "block"):
            raise ValueError(f"on_full: got {on_full!r} (expected 'drop' or 'block')")
        self.flush_interval_s = float(flush_interval_s)
        self.max_pending_bytes = int(max_pending_bytes)
        self.on_full = on_full
        self.started_at = utc_now()
        task = str(run_meta.get("task", "run"))
        self.path = self._make_dir(Path(root), task, subdir)
        attrs = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "started_at": _iso(self.started_at),
            **{k: to_json(v) for k, v in run_meta.items()},
            "provenance": provenance(),
        }
        attrs.setdefault("task", task)
        try:
            self.root = zarr.open_group(self.path, mode="w-", attributes=attrs)
            self._episodes_group = self.root.create_group("episodes")
        except (OSError, zarr.errors.ContainsGroupError, zarr.errors.ContainsArrayError) as exc:
            raise RecorderError(f"cannot create a recording at {self.path}: {exc}") from exc
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._wake = threading.Event()
        self._requested = 0
        self._completed = 0
        self._pending_bytes = 0
        self._active: list[EpisodeWriter] = []
        self._episodes: dict[int, EpisodeWriter] = {}
        self._error: BaseException | None = None
        self._stopping = False
        self._closed = False
        self.flush_count = 0
        self._thread = threading.Thread(target=self._run, name=f"recorder:{self.path.name}", daemon=True)
        self._thread.start()
        _open_recorders.add(self)
        log.info("recorder.open", path=str(self.path), flush_interval_s=self.flush_interval_s)

    @classmethod
    def for_run(cls, cfg: Config, extra: Mapping[str, Any] | None = None, **kwargs: Any) -> Recorder:
        """The recorder ``vista-rt run`` uses: ``cfg.recorder.out_dir``, its flush interval, the config."""
        meta = {"task": cfg.task.name, "seed": cfg.seed, "config": cfg, **(extra or {})}
        kwargs.setdefault("flush_interval_s", cfg.recorder.flush_interval_s)
        kwargs.setdefault("on_full", "block" if cfg.runtime.time_mode == "lockstep" else "drop")
        return cls(Path(cfg.recorder.out_dir), meta, **kwargs)

    @staticmethod
    def _make_dir(root: Path, task: str, subdir: bool) -> Path:
        if not subdir:
            if root.exists() and (not root.is_dir() or any(root.iterdir())):
                raise RecorderError(f"recording directory {root} exists and is not empty")
            return root
        stamp = utc_now().strftime("%Y%m%dT%H%M%SZ")
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", task).strip("-") or "run"
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create the recordings directory {root}: {exc}") from exc
        for n in range(1000):
            path = root / (f"{stamp}-{slug}" if n == 0 else f"{stamp}-{slug}-{n}")
            try:
                path.mkdir()
            except FileExistsError:
                continue
            except OSError as exc:
                raise RecorderError(f"cannot create {path}: {exc}") from exc
            return path
        raise RecorderError(f"cannot find a free recording name under {root} for {stamp}-{slug}")

    # ------------------------------------------------------------------ public API
    def start_episode(self, index: int, meta: Mapping[str, Any] | None = None) -> EpisodeWriter:
        """A writer for episode ``index``; the previous episode must have ended."""
        self._check_usable()
        if index < 0:
            raise RecorderError(f"episode index {index}: expected >= 0")
        if index in self._episodes:
            raise RecorderError(f"episode {index} was already recorded in {self.path}")
        open_eps = [e.index for e in self._episodes.values() if not e.ended]
        if open_eps:
            raise RecorderError(f"episode {open_eps[0]} is still open; end() it before starting episode {index}")
        ep = EpisodeWriter(self, index, meta or {})
        with self._lock:
            self._episodes[index] = ep
            self._active.append(ep)
        self._wake.set()
        return ep

    def end_episode(self, index: int, result: Mapping[str, Any] | None = None) -> None:
        ep = self._episodes.get(index)
        if ep is None:
            raise RecorderError(f"episode {index} was never started")
        ep.end(result)

    def flush(self, timeout_s: float = 60.0) -> None:
        """Block until everything appended so far is on disk."""
        if self._closed:
            return
        with self._cond:
            self._requested += 1
            ticket = self._requested
            self._wake.set()
            deadline = time.monotonic() + timeout_s
            while self._completed < ticket and self._error is None:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    break
                self._cond.wait(min(left, 0.5))
        self._raise_error()
        if self._completed < ticket:
            raise RecorderError(f"recorder at {self.path} did not flush within {timeout_s:.0f} s")

    @property
    def error(self) -> BaseException | None:
        """The exception that stopped the writer thread, if any."""
        return self._error

    @property
    def pending_bytes(self) -> int:
        return self._pending_bytes

    def close(self) -> None:
        """End any open episode (``status: aborted``), flush, write ``closed_at``. Idempotent."""
        if self._closed:
            return
        try:
            for ep in list(self._episodes.values()):
                if not ep.ended:
                    ep.end({"status": "aborted", "reason": "recorder closed before the episode ended"})
            self.flush()
        finally:
            self._closed = True
            _open_recorders.discard(self)
            with self._cond:
                self._stopping = True
                self._wake.set()
            self._thread.join(timeout=30.0)
        if self._error is None:
            try:
                self.root.attrs.update({"closed_at": _iso(utc_now())})
            except OSError as exc:
                raise RecorderError(f"cannot finish the recording at {self.path}: {exc}") from exc
        log.info("recorder.closed", path=str(self.path), flushes=self.flush_count)
        self._raise_error()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _check_usable(self) -> None:
        if self._closed:
            raise RecorderError(f"recorder at {self.path} is closed")
        self._raise_error()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise RecorderError(f"writing the recording at {self.path} failed: {self._error}") from self._error

    def _enqueue(self, s: _Stream, t: float, values: dict[str, Any], nbytes: int) -> None:
        if self._error is not None or self._closed:
            s.dropped += 1
            return
        if nbytes and self._pending_bytes + nbytes > self.max_pending_bytes:
            if self.on_full == "block":
                self._wait_for_room(nbytes)
            elif nbytes >= _BIG_RECORD:
                if s.dropped == 0:
                    log.warning("recorder.dropping", stream=s.name, pending_mb=round(self._pending_bytes / 2**20, 1))
                s.dropped += 1
                return
        with self._lock:
            s.pending.append((t, values))
            self._pending_bytes += nbytes
        s.count += 1

    def _wait_for_room(self, nbytes: int) -> None:
        with self._cond:
            self._wake.set()
            while (
                self._pending_bytes > 0
                and self._pending_bytes + nbytes > self.max_pending_bytes
                and self._error is None
                and self._thread.is_alive()
            ):
                self._cond.wait(0.5)

    def _end(self, ep: EpisodeWriter, result: dict[str, Any]) -> None:
        with self._lock:
            ep.result = result
        self.flush()

    def _run(self) -> None:
        while True:
            self._wake.wait(self.flush_interval_s)
            with self._cond:
                self._wake.clear()
                ticket = self._requested
                stopping = self._stopping
            if self._error is None:
                try:
                    self._flush_once()
                except Exception as exc:
                    log.error("recorder.write_failed", path=str(self.path), error=str(exc))
                    self._error = exc
            with self._cond:
                self._completed = max(self._completed, ticket)
                self._cond.notify_all()
            if stopping:
                return

    def _flush_once(self) -> None:
        with self._lock:
            # the result is taken with the rows: rows appended before end() are in this batch
            work: list[tuple[EpisodeWriter, list[tuple[_Stream, list[tuple[float, dict[str, Any]]]]], Any]] = []
            for ep in self._active:
                batches = []
                for s in ep._streams.values():
                    if s.pending:
                        batches.append((s, s.pending))
                        s.pending = []
                work.append((ep, batches, ep.result))
            self._pending_bytes = 0
            self._cond.notify_all()  # appenders waiting for room (on_full="block")
        if not work:
            return
        for ep, batches, _ in work:
            group = self._episode_group(ep)
            for s, rows in batches:
                self._write_stream(group, s, rows)
        # shapes last: every chunk a reader can see is complete
        for _, batches, _ in work:
            for s, _ in batches:
                for arr in s.arrays.values():
                    arr.commit()
                if s.records_dirty and s.group is not None:
                    s.group.attrs.update({"records": s.records})
                    s.records_dirty = False
        finished = []
        for ep, _, result in work:
            if result is not None and not ep.result_written and ep.group is not None:
                ep.group.attrs.update(
                    {
                        "complete": True,
                        "result": result,
                        "ended_at": _iso(utc_now()),
                        "records": ep.counts(),
                        "dropped": {n: s.dropped for n, s in ep._streams.items() if s.dropped},
                    }
                )
                ep.result_written = True
                finished.append(ep)
        if finished:
            with self._lock:
                self._active = [e for e in self._active if e not in finished]
        self.flush_count += 1

    def _episode_group(self, ep: EpisodeWriter) -> zarr.Group:
        if ep.group is None:
            ep.group = self._episodes_group.create_group(
                ep.name,
                attributes={
                    "index": ep.index,
                    "meta": ep.meta,
                    "started_at": _iso(ep.started_at),
                    "complete": False,
                },
            )
        return ep.group

    def _write_stream(self, episode: zarr.Group, s: _Stream, rows: list[tuple[float, dict[str, Any]]]) -> None:
        if s.group is None:
            g = episode
            parts = s.name.split("/")
            for part in parts[:-1]:
                g = g.require_group(part)
            attrs: dict[str, Any] = {STREAM_ATTR: {"kind": s.kind, "fields": list(s.specs)}}
            if s.kind == "events":
                attrs["records"] = []
            s.group = g.create_group(parts[-1], attributes=attrs)
            if s.kind == "arrays":
                s.arrays["t"] = AppendArray(s.group, "t", (), np.float64, attrs={"units": "s"})
                image_stream = s.name.startswith("camera/")
                for name, spec in s.specs.items():
                    frame = image_stream and len(spec.shape) >= 2  # images: one frame per chunk
                    s.arrays[name] = AppendArray(
                        s.group, name, spec.shape, spec.dtype, rows_per_chunk=1 if frame else None
                    )
        if s.kind == "events":
            s.records.extend({"t": to_json(t), **values} for t, values in rows)
            s.records_dirty = True
            return
        s.arrays["t"].write(np.fromiter((t for t, _ in rows), dtype=np.float64, count=len(rows)))
        for name, spec in s.specs.items():
            stacked = np.empty((len(rows), *spec.shape), spec.dtype)
            for i, (_, values) in enumerate(rows):
                stacked[i] = values[name]
            s.arrays[name].write(stacked)
