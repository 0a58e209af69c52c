"""One serial port, owned by one thread: transactions with timeouts, bounded retries, resync.

Everything that touches the port runs on the link's owner thread: jobs submitted from the
event loop (:meth:`SerialLink.call` awaits them with a deadline) and a periodic status poll.
pyserial releases the GIL while it waits in ``select``, so a thread is enough; the event loop
never blocks on the port.

A transaction (:meth:`SerialLink.transact`) writes one request and reads until the scanner finds
a CRC-valid frame that the caller's ``match`` accepts, discarding garbage, frames with a bad CRC
and replies that belong to someone else. Its deadline is the wire time of the request and of
the expected reply at the configured baud plus ``timeout_s`` of device silence. A failed attempt
is repeated at most ``retries`` times; then one of :class:`hw.errors.HalTimeoutError` (nothing
came back), :class:`hw.errors.ProtocolError` (bytes came back, no valid frame) or
:class:`hw.errors.HalConnectionError` (the port itself failed) is raised with one clear line.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import serial
import structlog

from hw.errors import HalConnectionError, HalError, HalTimeoutError, ProtocolError
from hw.grippers.framing import Scan

log = structlog.get_logger(__name__)

T = TypeVar("T")
F = TypeVar("F")

_STOP = object()
BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop


@dataclass(slots=True)
class LinkStats:
    transactions: int = 0
    attempts: int = 0
    retries: int = 0
    timeouts: int = 0  # failed attempts with no byte received
    protocol_errors: int = 0  # failed attempts with bytes but no valid frame
    bad_crc: int = 0
    skipped_bytes: int = 0  # garbage, rejected candidates and stale bytes discarded
    foreign_frames: int = 0  # valid frames that did not answer the request
    polls: int = 0
    poll_failures: int = 0


class SerialLink:
    """Owner thread of one serial port (``url`` is a device path or any pyserial URL)."""

    def __init__(
        self,
        device: str,
        url: str,
        baudrate: int,
        *,
        timeout_s: float,
        retries: int,
        poll: Callable[[], None] | None = None,
        poll_period_s: float = 0.01,
    ) -> None:
        if timeout_s <= 0 or retries < 0 or poll_period_s <= 0 or baudrate <= 0:
            raise ValueError("timeout_s, poll_period_s and baudrate must be > 0 and retries >= 0")
        self.device = device
        self.url = url
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.retries = retries
        self.poll_period_s = poll_period_s
        self.stats = LinkStats()
        self._poll = poll
        self._poll_enabled = False
        self._ser: serial.SerialBase | None = None
        self._jobs: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._exited: concurrent.futures.Future[None] = concurrent.futures.Future()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name=f"serial-{self.device}", daemon=True)
        self._thread.start()

    def open_port(self) -> None:
        """Open the port (owner thread; run it as the first job)."""
        self._require_owner()
        if self._ser is not None:
            return
        try:
            ser = serial.serial_for_url(
                self.url,
                baudrate=self.baudrate,
                timeout=self.timeout_s,
                write_timeout=max(0.2, 4 * self.timeout_s),
                exclusive=True,
            )
            ser.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise HalConnectionError(
                f"cannot open serial port {self.url!r} at {self.baudrate} baud: {exc}", device=self.device
            ) from exc
        self._ser = ser

    def set_polling(self, enabled: bool) -> None:
        self._poll_enabled = enabled

    def submit(self, fn: Callable[[], T]) -> concurrent.futures.Future[T]:
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()
        if self._stopping or self._thread is None:
            fut.set_exception(HalConnectionError("serial link is not running", device=self.device))
            return fut
        self._jobs.put((fut, fn))
        return fut

    async def call(self, fn: Callable[[], T], *, what: str, timeout: float) -> T:
        """Run ``fn`` on the owner thread; HalTimeoutError if it is not done within ``timeout``."""
        fut = self.submit(fn)
        try:
            async with asyncio.timeout(timeout):
                return await asyncio.wrap_future(fut)
        except HalError:
            raise
        except TimeoutError as exc:
            fut.cancel()
            raise HalTimeoutError(
                f"{what} did not complete within {timeout * 1000:.0f} ms", device=self.device
            ) from exc

    def stop(self) -> None:
        """Ask the owner thread to close the port and exit (any thread; does not wait)."""
        if self._stopping:
            return
        self._stopping = True
        self._jobs.put(_STOP)
        ser = self._ser
        if ser is not None and hasattr(ser, "cancel_read"):
            try:
                ser.cancel_read()
            except (OSError, serial.SerialException):
                pass
        if self._thread is None and not self._exited.done():
            self._exited.set_result(None)

    async def aclose(self, timeout: float = 1.0) -> None:
        self.stop()
        try:
            async with asyncio.timeout(timeout):
                await asyncio.wrap_future(self._exited)
        except TimeoutError:
            log.warning("serial owner thread did not exit in time", device=self.device, timeout_s=timeout)

    # ------------------------------------------------------------------ transactions
    def wire_time(self, nbytes: int) -> float:
        return nbytes * BITS_PER_BYTE / self.baudrate

    def transact(
        self,
        request: bytes,
        scanner: Callable[[bytearray], Scan[F]],
        match: Callable[[F], bool],
        *,
        what: str,
        reply_len: int,
        retries: int | None = None,
    ) -> F:
        """Write ``request`` and return the first valid frame that ``match`` accepts (owner thread)."""
        self._require_owner()
        ser = self._port()
        tries = (self.retries if retries is None else retries) + 1
        self.stats.transactions += 1
        detail = ""
        got_bytes = False
        for attempt in range(tries):
            if attempt:
                self.stats.retries += 1
            self.stats.attempts += 1
            found, got_bytes, detail = self._attempt(ser, request, scanner, match, reply_len)
            if found:
                return found[0]
            if got_bytes:
                self.stats.protocol_errors += 1
            else:
                self.stats.timeouts += 1
        attempts = f"{tries} attempt{'s' if tries > 1 else ''}"
        if got_bytes:
            raise ProtocolError(f"no valid reply to {what} in {attempts}: {detail}", device=self.device)
        raise HalTimeoutError(
            f"no reply to {what} within {self.timeout_s * 1000:.0f} ms ({attempts} at {self.baudrate} baud)",
            device=self.device,
        )

    def send(self, request: bytes) -> None:
        """Write without waiting for a reply (owner thread)."""
        self._require_owner()
        ser = self._port()
        try:
            ser.write(request)
            ser.flush()
        except serial.SerialTimeoutException as exc:
            raise HalTimeoutError(f"serial write blocked: {exc}", device=self.device) from exc
        except (serial.SerialException, OSError) as exc:
            raise HalConnectionError(f"serial port {self.url!r} failed: {exc}", device=self.device) from exc

    def _attempt(
        self,
        ser: serial.SerialBase,
        request: bytes,
        scanner: Callable[[bytearray], Scan[F]],
        match: Callable[[F], bool],
        reply_len: int,
    ) -> tuple[tuple[F] | None, bool, str]:
        stats = self.stats
        try:
            stale = ser.in_waiting
            if stale:
                stats.skipped_bytes += len(ser.read(stale))
            ser.write(request)
            ser.flush()
            deadline = time.monotonic() + self.wire_time(len(request) + reply_len) + self.timeout_s
            buf = bytearray()
            got = False
            bad = skipped = foreign = 0
            incomplete = False
            while True:
                res = scanner(buf)
                bad += res.bad_crc
                skipped += res.skipped
                if res.consumed:
                    del buf[: res.consumed]
                if res.frame is not None:
                    if match(res.frame):
                        stats.bad_crc += bad
                        stats.skipped_bytes += skipped
                        stats.foreign_frames += foreign
                        return (res.frame,), True, ""
                    foreign += 1
                    continue
                incomplete = res.incomplete
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                ser.timeout = remaining
                # wake on every arrival rather than waiting for res.need bytes: a false header
                # announcing a long frame must not hide a good frame that completes sooner
                chunk = ser.read(max(1, ser.in_waiting))
                if chunk:
                    got = True
                    buf.extend(chunk)
        except serial.SerialTimeoutException as exc:
            raise HalTimeoutError(f"serial write blocked: {exc}", device=self.device) from exc
        except (serial.SerialException, OSError) as exc:
            raise HalConnectionError(f"serial port {self.url!r} failed: {exc}", device=self.device) from exc
        stats.bad_crc += bad
        stats.skipped_bytes += skipped + len(buf)
        stats.foreign_frames += foreign
        parts = []
        if bad:
            parts.append(f"{bad} frame{'s' if bad > 1 else ''} with a bad CRC")
        if incomplete and buf:
            parts.append(f"truncated frame ({len(buf)} bytes)")
        garbage = skipped + (0 if incomplete else len(buf))
        if garbage:
            parts.append(f"{garbage} unframed bytes")
        if foreign:
            parts.append(f"{foreign} frames not answering the request")
        return None, got, ", ".join(parts) or "no frame"

    # ------------------------------------------------------------------ owner thread
    def _require_owner(self) -> None:
        if threading.current_thread() is not self._thread:
            raise RuntimeError(f"{self.device}: serial I/O must run on the link's owner thread (use call/submit)")

    def _port(self) -> serial.SerialBase:
        if self._ser is None:
            raise HalConnectionError("serial port is not open", device=self.device)
        return self._ser

    def _run(self) -> None:
        next_poll = time.monotonic()
        try:
            while not self._stopping:
                now = time.monotonic()
                polling = self._poll is not None and self._poll_enabled and self._ser is not None
                if polling and now >= next_poll:
                    self._run_poll()
                    next_poll += self.poll_period_s
                    after = time.monotonic()
                    if next_poll <= after:  # overran: skip whole periods rather than burst
                        next_poll = after + self.poll_period_s
                    continue
                try:
                    item = self._jobs.get(timeout=max(0.0, next_poll - now) if polling else 0.05)
                except queue.Empty:
                    continue
                if item is _STOP:
                    break
                fut, fn = item
                if not fut.set_running_or_notify_cancel():
                    continue
                try:
                    fut.set_result(fn())
                except BaseException as exc:  # handed to the awaiting coroutine
                    fut.set_exception(exc)
        finally:
            self._drain_jobs()
            ser, self._ser = self._ser, None
            if ser is not None:
                try:
                    ser.close()
                except (OSError, serial.SerialException):
                    pass
            if not self._exited.done():
                self._exited.set_result(None)

    def _run_poll(self) -> None:
        poll = self._poll
        if poll is None:
            return
        self.stats.polls += 1
        try:
            poll()
        except HalError:
            self.stats.poll_failures += 1
        except Exception:
            self.stats.poll_failures += 1
            log.exception("status poll raised", device=self.device)

    def _drain_jobs(self) -> None:
        while True:
            try:
                item = self._jobs.get_nowait()
            except queue.Empty:
                return
            if item is _STOP:
                continue
            fut, _fn = item
            if fut.set_running_or_notify_cancel():
                fut.set_exception(HalConnectionError("serial link stopped", device=self.device))
