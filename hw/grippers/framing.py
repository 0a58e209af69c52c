"""What a frame scanner returns, and a byte stream that scans for frames.

Both protocols are scanned the same way: look for a plausible header, wait until the frame it
announces is complete, check its CRC; on a bad CRC or an impossible header drop one byte and
look again (resynchronisation). A scanner never raises on any input.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

F = TypeVar("F")


@dataclass(frozen=True, slots=True)
class Scan(Generic[F]):
    """Result of scanning the front of a byte buffer.

    ``consumed`` bytes may be dropped from the front of the buffer: the garbage and rejected
    candidates before ``frame`` plus the frame itself. When ``frame`` is None, ``need`` is how
    many more bytes the scanner needs before it can decide anything new (at least 1).
    """

    frame: F | None
    consumed: int
    skipped: int  # bytes discarded as garbage or as part of rejected candidates
    bad_crc: int  # candidates rejected for their CRC
    need: int = 1
    incomplete: bool = False  # a plausible frame was started but not finished


Scanner = Callable[[bytes | bytearray], Scan[F]]


class FrameStream(Generic[F]):
    """Accumulate bytes and pull out every complete valid frame (emulators, tests)."""

    def __init__(self, scanner: Scanner[F]) -> None:
        self._scan = scanner
        self._buf = bytearray()
        self.skipped = 0
        self.bad_crc = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def clear(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes | bytearray) -> list[F]:
        self._buf.extend(data)
        out: list[F] = []
        while self._buf:
            res = self._scan(self._buf)
            self.skipped += res.skipped
            self.bad_crc += res.bad_crc
            if res.consumed:
                del self._buf[: res.consumed]
            if res.frame is None:
                break
            out.append(res.frame)
        return out
