"""Fixed-capacity ring buffer of timestamped numpy records, safe against torn reads.

Every slot is preallocated. A write stamps the record with a sequence number (0, 1, 2, ...)
and a capture time. Readers ask for the latest entry, the last ``k`` entries, or the entry
nearest to a time; they get copies. Slots are guarded by a per-slot seqlock (odd while being
written), so a reader on another thread, or in another process when the buffer lives in
shared memory, never returns a half-written record: it retries instead. One writer at a time.

Overwrites (writes that evict an entry) are counted.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np
import numpy.typing as npt

FieldSpec = Mapping[str, tuple[tuple[int, ...], npt.DTypeLike]]

_HEADER = 8  # int64 write count
_MAX_RETRIES = 1000


@dataclass(frozen=True, slots=True)
class Entry:
    seq: int
    t: float
    values: dict[str, np.ndarray[Any, Any]]

    def __getitem__(self, key: str) -> np.ndarray[Any, Any]:
        return self.values[key]


@dataclass(frozen=True, slots=True)
class Batch:
    """``k`` consecutive entries, oldest first; each field stacked along axis 0."""

    seq: npt.NDArray[np.int64]
    t: npt.NDArray[np.float64]
    values: dict[str, np.ndarray[Any, Any]]

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    def __getitem__(self, key: str) -> np.ndarray[Any, Any]:
        return self.values[key]


class TornReadError(RuntimeError):
    """A reader could not get a consistent copy (the writer kept lapping it)."""


def _layout(fields: FieldSpec, capacity: int) -> tuple[int, dict[str, tuple[int, tuple[int, ...], np.dtype[Any]]]]:
    offset = _HEADER + capacity * 8 * 2  # slot seqlocks + timestamps
    out: dict[str, tuple[int, tuple[int, ...], np.dtype[Any]]] = {}
    for name, (shape, dtype) in fields.items():
        dt = np.dtype(dtype)
        offset = (offset + 63) // 64 * 64
        out[name] = (offset, tuple(shape), dt)
        offset += capacity * int(math.prod(shape)) * dt.itemsize
    return offset, out


class RingBuffer:
    def __init__(self, fields: FieldSpec, capacity: int, *, shm_name: str | None = None, create: bool = True) -> None:
        if capacity < 1:
            raise ValueError(f"ring buffer capacity must be >= 1, got {capacity}")
        if not fields:
            raise ValueError("ring buffer needs at least one field")
        self.capacity = capacity
        self.fields = {k: (tuple(s), np.dtype(d)) for k, (s, d) in fields.items()}
        size, layout = _layout(fields, capacity)
        self._shm: shared_memory.SharedMemory | None = None
        if shm_name is None:
            buf: Any = bytearray(size)
        else:
            self._shm = shared_memory.SharedMemory(name=shm_name, create=create, size=size if create else 0)
            buf = self._shm.buf
        self._owner = shm_name is None or create
        self._count = np.ndarray((1,), dtype=np.int64, buffer=buf, offset=0)
        self._slot_seq = np.ndarray((capacity,), dtype=np.int64, buffer=buf, offset=_HEADER)
        self._t = np.ndarray((capacity,), dtype=np.float64, buffer=buf, offset=_HEADER + capacity * 8)
        self._data = {
            name: np.ndarray((capacity, *shape), dtype=dt, buffer=buf, offset=off)
            for name, (off, shape, dt) in layout.items()
        }
        if self._owner:
            self._count[0] = 0
            self._slot_seq[:] = 0
            self._t[:] = np.nan

    # ------------------------------------------------------------------ writer
    def write(self, t: float, **values: Any) -> int:
        """Append one record; every field must be given. Returns its sequence number."""
        missing = self._data.keys() - values.keys()
        extra = values.keys() - self._data.keys()
        if missing or extra:
            raise KeyError(f"ring buffer write: missing fields {sorted(missing)}, unknown fields {sorted(extra)}")
        seq = int(self._count[0])
        slot = seq % self.capacity
        self._slot_seq[slot] = 2 * seq + 1  # odd: write in progress
        self._t[slot] = t
        for name, arr in self._data.items():
            arr[slot] = values[name]
        self._slot_seq[slot] = 2 * seq + 2  # even: seq complete
        self._count[0] = seq + 1
        return seq

    # ------------------------------------------------------------------ stats
    @property
    def count(self) -> int:
        """Records written so far."""
        return int(self._count[0])

    @property
    def overwrites(self) -> int:
        """Records evicted by newer ones."""
        return max(0, self.count - self.capacity)

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    # ------------------------------------------------------------------ readers
    def _read_slot(self, seq: int) -> Entry | None:
        slot = seq % self.capacity
        want = 2 * seq + 2
        for _ in range(_MAX_RETRIES):
            before = int(self._slot_seq[slot])
            if before > want:
                return None  # overwritten by a newer record
            if before != want:
                continue  # being written
            t = float(self._t[slot])
            vals = {k: a[slot].copy() for k, a in self._data.items()}
            if int(self._slot_seq[slot]) == want:
                return Entry(seq=seq, t=t, values=vals)
        raise TornReadError(f"could not read slot for seq {seq} consistently")

    def latest(self) -> Entry | None:
        for _ in range(_MAX_RETRIES):
            n = self.count
            if n == 0:
                return None
            e = self._read_slot(n - 1)
            if e is not None:
                return e
        raise TornReadError("writer kept lapping latest()")

    def get(self, seq: int) -> Entry | None:
        """The record with this sequence number, or None if it was evicted or never written."""
        if seq < 0 or seq >= self.count:
            return None
        return self._read_slot(seq)

    def last(self, k: int) -> Batch:
        """The newest ``min(k, len(self))`` records, oldest first."""
        if k < 1:
            raise ValueError(f"last(k) needs k >= 1, got {k}")
        for _ in range(_MAX_RETRIES):
            n = self.count
            k_eff = min(k, n, self.capacity)
            entries = [self._read_slot(s) for s in range(n - k_eff, n)]
            if all(e is not None for e in entries):
                ents = [e for e in entries if e is not None]
                return self._stack(ents)
        raise TornReadError("writer kept lapping last()")

    def nearest(self, t: float) -> Entry | None:
        """The record whose capture time is closest to ``t``."""
        for _ in range(_MAX_RETRIES):
            n = self.count
            if n == 0:
                return None
            lo = max(0, n - self.capacity)
            seqs = np.arange(lo, n)
            ts = self._t[seqs % self.capacity].copy()
            best = int(seqs[int(np.nanargmin(np.abs(ts - t)))])
            e = self._read_slot(best)
            if e is not None and e.t == ts[best - lo]:
                return e
        raise TornReadError("writer kept lapping nearest()")

    def _stack(self, entries: list[Entry]) -> Batch:
        if not entries:
            return Batch(
                seq=np.zeros((0,), np.int64),
                t=np.zeros((0,), np.float64),
                values={k: np.zeros((0, *s), d) for k, (s, d) in self.fields.items()},
            )
        return Batch(
            seq=np.array([e.seq for e in entries], dtype=np.int64),
            t=np.array([e.t for e in entries], dtype=np.float64),
            values={k: np.stack([e.values[k] for e in entries]) for k in self.fields},
        )

    # ------------------------------------------------------------------ shared memory
    @property
    def shm_name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    def close(self) -> None:
        """Release shared memory (and unlink it if this buffer created it). Idempotent."""
        if self._shm is None:
            return
        shm, self._shm = self._shm, None
        # drop views before closing the mapping
        self._data = {}
        del self._count, self._slot_seq, self._t
        shm.close()
        if self._owner:
            shm.unlink()
