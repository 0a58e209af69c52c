"""The serving loop shared by the protocol emulators: wire timing and fault injection.

Timing follows the wire at the configured baud (8N1, 10 bits per byte): a request counts as
received one wire time after its first byte showed up, the device answers after its reply
delay, and the reply is written in ~1 ms chunks, each when its last byte would have finished
transmitting.

Reply faults (``inject(kind, count)``; ``count=-1`` until :meth:`clear_faults`):

* ``no_reply``: the request is swallowed (a stalled device);
* ``bad_crc``: the reply's last CRC byte is flipped;
* ``partial``: only the first half of the reply is sent;
* ``garbage``: 1..12 random bytes are sent before the reply.

:meth:`send_garbage` writes random bytes at once, outside any transaction.
"""

from __future__ import annotations

import abc
import random
import threading
import time
from typing import Any, Generic, TypeVar

import serial
import structlog

from hw.grippers.framing import FrameStream, Scan

log = structlog.get_logger(__name__)

F = TypeVar("F")

REPLY_FAULTS = ("no_reply", "bad_crc", "partial", "garbage")


def sleep_until(t: float) -> None:
    delay = t - time.monotonic()
    if delay > 0:
        time.sleep(delay)


class Emulator(abc.ABC, Generic[F]):
    """A device that answers request frames on a serial port."""

    def __init__(self, baudrate: int, *, reply_delay_s: float, seed: int = 0) -> None:
        if baudrate <= 0 or reply_delay_s < 0:
            raise ValueError("baudrate must be > 0 and reply_delay_s >= 0")
        self.baudrate = baudrate
        self.reply_delay_s = reply_delay_s
        self.lock = threading.RLock()
        self.requests = 0
        self.replies = 0
        self._faults: dict[str, int] = {}
        self._rng = random.Random(seed)
        self._pending_garbage = bytearray()

    # ------------------------------------------------------------ device model (under lock)
    @abc.abstractmethod
    def scan_request(self, buf: bytes | bytearray) -> Scan[F]: ...

    @abc.abstractmethod
    def frame_length(self, frame: F) -> int: ...

    @abc.abstractmethod
    def handle(self, frame: F, now: float) -> bytes | None:
        """The reply to one request, or None when the device stays silent."""

    @abc.abstractmethod
    def step(self, now: float) -> None:
        """Advance the physical model to ``now`` (monotonic seconds)."""

    @abc.abstractmethod
    def snapshot(self) -> dict[str, Any]:
        """The emulated device's state, for tests and tools."""

    # ------------------------------------------------------------ control (any thread)
    def inject(self, kind: str, count: int = -1) -> None:
        if kind not in REPLY_FAULTS:
            raise ValueError(f"unknown reply fault {kind!r}; expected one of {', '.join(REPLY_FAULTS)}")
        with self.lock:
            if count == 0:
                self._faults.pop(kind, None)
            else:
                self._faults[kind] = count

    def clear_faults(self) -> None:
        with self.lock:
            self._faults.clear()

    def send_garbage(self, n: int) -> None:
        with self.lock:
            self._pending_garbage.extend(self._rng.randbytes(n))

    # ------------------------------------------------------------ serving
    def wire_time(self, nbytes: int) -> float:
        return nbytes * 10.0 / self.baudrate

    def _take(self, kind: str) -> bool:
        left = self._faults.get(kind, 0)
        if left == 0:
            return False
        if left > 0:
            if left == 1:
                del self._faults[kind]
            else:
                self._faults[kind] = left - 1
        return True

    def _apply_faults(self, reply: bytes) -> bytes | None:
        with self.lock:
            if self._take("no_reply"):
                return None
            if self._take("bad_crc"):
                reply = reply[:-1] + bytes([reply[-1] ^ 0x5A])
            if self._take("partial"):
                reply = reply[: max(1, len(reply) // 2)]
            if self._take("garbage"):
                reply = self._rng.randbytes(self._rng.randint(1, 12)) + reply
        return reply

    def write_paced(self, ser: serial.SerialBase, data: bytes) -> None:
        per_byte = 10.0 / self.baudrate
        chunk = max(1, int(0.001 / per_byte))
        t0 = time.monotonic()
        for i in range(0, len(data), chunk):
            part = data[i : i + chunk]
            sleep_until(t0 + (i + len(part)) * per_byte)
            ser.write(part)

    def serve(self, ser: serial.SerialBase, stop: threading.Event) -> None:
        """Answer requests on ``ser`` until ``stop`` is set."""
        stream: FrameStream[F] = FrameStream(self.scan_request)
        ser.timeout = 0.002
        first_byte_at: float | None = None
        while not stop.is_set():
            try:
                data = ser.read(max(1, ser.in_waiting))
            except serial.SerialException as exc:
                log.warning("emulator port failed", error=str(exc))
                time.sleep(0.01)
                continue
            now = time.monotonic()
            with self.lock:
                self.step(now)
                garbage = bytes(self._pending_garbage)
                self._pending_garbage.clear()
            if garbage:
                self.write_paced(ser, garbage)
            if not data:
                continue
            if first_byte_at is None:  # a pty delivers a request at once: take it as its first byte
                first_byte_at = now
            frames = stream.feed(data)
            for frame in frames:
                received = first_byte_at + self.wire_time(self.frame_length(frame))
                sleep_until(received + self.reply_delay_s)
                first_byte_at = received
                with self.lock:
                    self.requests += 1
                    now = time.monotonic()
                    self.step(now)
                    reply = self.handle(frame, now)
                if reply is None:
                    continue
                out = self._apply_faults(reply)
                if out is None:
                    continue
                self.write_paced(ser, out)
                with self.lock:
                    self.replies += 1
            if stream.pending == 0:
                first_byte_at = None
