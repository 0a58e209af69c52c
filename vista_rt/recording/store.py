"""Append-only zarr v3 arrays that stay readable when the writer is killed.

Each :class:`AppendArray` grows along axis 0. A write puts the chunks on disk first, through a
view of the array with the grown shape that exists only in memory, and :meth:`commit` writes the
array's ``zarr.json`` with the new shape afterwards. zarr's LocalStore writes every key to a
temporary file and renames it into place, so each file is either the old or the new version;
together with that order, a reader (plain ``zarr.open_group``) always sees a shape whose chunks
are complete. The last, partial chunk is kept in memory so that the next write rewrites it whole
(a chunk is never read back).

Encodings: a floating-point field named ``depth`` (or ``*_depth``) is stored as ``uint16`` in
units of 0.1 mm (:data:`DEPTH_UNIT_M`; RealSense D405's native unit), range 0 to 6.5535 m, with
0 meaning "no depth" (NaN, <= 0 or beyond the range). The array's attributes say so, and the
readers in this package decode it back to float32 metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr
from zarr.codecs import BloscCodec

DEPTH_UNIT_M = 1e-4
DEPTH_ENCODING = "depth_uint16"
# zstd at level 1 behind a byte shuffle: ~1 ms per 320x240 frame on one core, 1.8x on depth
CODEC = BloscCodec(cname="zstd", clevel=1, shuffle="shuffle")
RUN_CHUNK_BYTES = 1 << 16  # run recordings: rows per chunk so a chunk is ~64 KiB (1 frame for images)
DATASET_CHUNK_BYTES = 1 << 20  # datasets: ~1 MiB chunks for sequential training reads
MAX_CHUNK_ROWS = 4096

Array = npt.NDArray[Any]


def is_depth_field(name: str, dtype: np.dtype[Any]) -> bool:
    return (name == "depth" or name.endswith("_depth")) and np.issubdtype(dtype, np.floating)


def encode_depth(metres: Array) -> npt.NDArray[np.uint16]:
    """Float metres -> uint16 in units of 0.1 mm; NaN, <= 0 and > 6.5535 m become 0."""
    q = np.multiply(metres, np.float32(1.0 / DEPTH_UNIT_M), dtype=np.float32)
    np.rint(q, out=q)
    q[~(q <= 65535.0) | (q < 0.0)] = 0.0  # NaN compares False: it lands here too
    return q.astype(np.uint16)


def decode(values: Array, attrs: Mapping[str, Any]) -> Array:
    """Undo the encoding named in an array's attributes (depth -> float32 metres, 0 stays 0)."""
    if attrs.get("encoding") == DEPTH_ENCODING:
        return (values.astype(np.float32) * np.float32(attrs.get("unit_m", DEPTH_UNIT_M))).astype(np.float32)
    return values


def chunk_rows(row_shape: tuple[int, ...], dtype: np.dtype[Any], target_bytes: int) -> int:
    row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * dtype.itemsize)
    rows = max(1, target_bytes // row_bytes)
    return int(min(MAX_CHUNK_ROWS, 1 << (rows.bit_length() - 1)))


class AppendArray:
    """One growing array, written from one thread: :meth:`write` (chunks) then :meth:`commit` (shape)."""

    def __init__(
        self,
        group: zarr.Group,
        name: str,
        row_shape: tuple[int, ...],
        dtype: npt.DTypeLike,
        *,
        target_chunk_bytes: int = RUN_CHUNK_BYTES,
        rows_per_chunk: int | None = None,
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        source = np.dtype(dtype)
        self.name = name
        self.row_shape = tuple(int(s) for s in row_shape)
        self.encoding: str | None = DEPTH_ENCODING if is_depth_field(name, source) else None
        self.dtype = np.dtype(np.uint16) if self.encoding else source
        attributes: dict[str, Any] = dict(attrs or {})
        if self.encoding:
            attributes |= {"encoding": DEPTH_ENCODING, "unit_m": DEPTH_UNIT_M, "invalid": 0, "units": "m"}
        self.rows_per_chunk = rows_per_chunk or chunk_rows(self.row_shape, self.dtype, target_chunk_bytes)
        self.array = group.create_array(
            name,
            shape=(0, *self.row_shape),
            chunks=(self.rows_per_chunk, *self.row_shape),
            dtype=self.dtype,
            compressors=CODEC,
            fill_value=0,
            attributes=attributes,
        )
        self.length = 0  # rows whose shape is on disk (what readers see)
        self.written = 0  # rows whose chunks are on disk
        self._tail: Array = np.empty((0, *self.row_shape), self.dtype)

    def write(self, rows: Array) -> None:
        """Put ``rows`` (already stacked along axis 0) into chunks; readers do not see them yet."""
        if rows.shape[0] == 0:
            return
        if rows.shape[1:] != self.row_shape:
            raise ValueError(f"array {self.name!r}: rows of shape {rows.shape[1:]}, expected {self.row_shape}")
        data = encode_depth(rows) if self.encoding else np.asarray(rows, dtype=self.dtype)
        if self._tail.shape[0]:
            data = np.concatenate([self._tail, data])
        start = self.written - self._tail.shape[0]
        end = start + data.shape[0]
        current = self.array.async_array
        grown = zarr.AsyncArray(
            metadata=current.metadata.update_shape((end, *self.row_shape)),
            store_path=current.store_path,
            config=current.config,
        )
        zarr.Array(grown)[start:end] = data
        self.written = end
        keep = end % self.rows_per_chunk
        self._tail = data[data.shape[0] - keep :].copy() if keep else data[:0]

    def commit(self) -> None:
        """Publish the written rows: write ``zarr.json`` with the new shape."""
        if self.written != self.length:
            self.array.resize((self.written, *self.row_shape))
            self.length = self.written
