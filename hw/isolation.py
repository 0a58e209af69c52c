"""Keep vendor libraries that can block off the event loop — and out of its process.

ur_rtde's constructor can block forever *holding the GIL* when the peer accepts but never
answers, and ``rs.pipeline.start()`` holds it ~15 s without a camera (DESIGN.md §3). A thread
cannot contain that: every Python thread of the process stops, the watchdog included. So a
driver that wraps such a library lives in a child process owned by a :class:`ProcessHost`:

* the child constructs the driver (``factory()``), reports ready, then serves method calls
  sent over a pipe, and optionally runs ``driver.cycle()`` at a fixed rate with absolute
  deadlines between calls (the UR3 servo loop, a camera's frame pump);
* the parent awaits replies on the pipe's file descriptor from the event loop (no thread),
  every call bounded by a timeout that raises :class:`hw.errors.HalTimeoutError`;
* a child that misses its deadline is presumed hung: the host stops sending to it and
  ``close()`` terminates, then kills it. Nothing the child does can stall the parent.

The factory and its arguments must be picklable (module-level callables): the child is
started with the ``spawn`` method so that it shares no locks or threads with the parent.
"""

from __future__ import annotations

import asyncio
import itertools
import multiprocessing as mp
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import structlog

from hw import errors

log = structlog.get_logger(__name__)

_READY = "__ready__"
_CLOSE = "__close__"


@dataclass(frozen=True, slots=True)
class _Reply:
    call_id: int
    ok: bool
    value: Any
    error_type: str = ""
    error_text: str = ""


def _rebuild_error(name: str, text: str, device: str) -> errors.HalError:
    cls = getattr(errors, name, None)
    if isinstance(cls, type) and issubclass(cls, errors.HalError):
        return cls(text)
    return errors.DeviceFaultError(f"{name}: {text}", device=device)


def _child_main(conn: Connection, factory: Callable[[], Any], cycle_hz: float) -> None:
    """Entry point of the child process."""
    try:
        driver = factory()
    except BaseException as exc:
        conn.send(_Reply(-1, False, None, type(exc).__name__, f"{exc}"))
        return
    conn.send(_Reply(-1, True, _READY))
    period = 1.0 / cycle_hz if cycle_hz > 0 else None
    cycle = getattr(driver, "cycle", None) if period else None
    next_t = time.monotonic()
    try:
        while True:
            wait = max(0.0, next_t - time.monotonic()) if cycle is not None and period is not None else 1.0
            if conn.poll(wait):
                msg = conn.recv()
                if msg == _CLOSE:
                    break
                call_id, method, args, kwargs = msg
                try:
                    value = getattr(driver, method)(*args, **kwargs)
                    conn.send(_Reply(call_id, True, value))
                except BaseException as exc:
                    conn.send(
                        _Reply(call_id, False, None, type(exc).__name__, f"{exc}\n{traceback.format_exc(limit=3)}")
                    )
                continue
            if cycle is not None and period is not None:
                cycle()
                next_t += period
                now = time.monotonic()
                if now > next_t:  # overrun: skip whole cycles, never burst
                    next_t += ((now - next_t) // period + 1) * period
    finally:
        close = getattr(driver, "close", None)
        if callable(close):
            close()


class ProcessHost:
    """A driver object in a child process, called with deadlines from the event loop."""

    def __init__(
        self,
        name: str,
        factory: Callable[[], Any],
        *,
        start_timeout: float = 10.0,
        call_timeout: float = 1.0,
        cycle_hz: float = 0.0,
    ) -> None:
        self.name = name
        self._factory = factory
        self.start_timeout = start_timeout
        self.call_timeout = call_timeout
        self.cycle_hz = cycle_hz
        self._proc: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._ids = itertools.count()
        self._pending: dict[int, asyncio.Future[_Reply]] = {}
        self._ready: asyncio.Future[_Reply] | None = None
        self._hung = False
        self._dead = False
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and not self._hung and not self._dead

    @property
    def hung(self) -> bool:
        return self._hung

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    async def start(self) -> None:
        if self._proc is not None:
            return
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=_child_main, args=(child, self._factory, self.cycle_hz), name=f"vista-rt:{self.name}", daemon=True
        )
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        self._loop = asyncio.get_running_loop()
        self._ready = self._loop.create_future()
        self._loop.add_reader(parent.fileno(), self._on_readable)
        try:
            async with asyncio.timeout(self.start_timeout):
                reply = await self._ready
        except TimeoutError:
            self._hung = True
            self.kill()
            raise errors.HalTimeoutError(
                f"driver did not come up within {self.start_timeout:.1f} s (the device may be stalled); child killed",
                device=self.name,
            ) from None
        if not reply.ok:
            self.kill()
            raise _rebuild_error(reply.error_type, reply.error_text, self.name)
        log.debug("process_host.started", device=self.name, pid=proc.pid)

    def _on_readable(self) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            while conn.poll():
                reply: _Reply = conn.recv()
                if reply.call_id == -1:
                    if self._ready is not None and not self._ready.done():
                        self._ready.set_result(reply)
                    continue
                fut = self._pending.pop(reply.call_id, None)
                if fut is not None and not fut.done():
                    fut.set_result(reply)
        except (EOFError, OSError):
            self._on_child_gone()

    def _on_child_gone(self) -> None:
        self._dead = True
        if self._loop is not None and self._conn is not None:
            try:
                self._loop.remove_reader(self._conn.fileno())
            except (ValueError, OSError):
                pass
        exc = errors.HalConnectionError("driver process exited", device=self.name)
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(exc)
        self._pending.clear()
        if self._ready is not None and not self._ready.done():
            self._ready.set_exception(exc)

    async def call(self, method: str, *args: Any, timeout: float | None = None, **kwargs: Any) -> Any:
        """Call ``driver.method(*args, **kwargs)`` in the child; bounded by ``timeout``."""
        if self._conn is None or self._loop is None:
            raise errors.DeviceClosedError("driver process not started", device=self.name)
        if self._hung:
            raise errors.HalTimeoutError("driver process is hung; refusing further calls", device=self.name)
        if self._dead or (self._proc is not None and not self._proc.is_alive()):
            raise errors.HalConnectionError("driver process is not running", device=self.name)
        call_id = next(self._ids)
        fut: asyncio.Future[_Reply] = self._loop.create_future()
        self._pending[call_id] = fut
        try:
            self._conn.send((call_id, method, args, kwargs))
        except (BrokenPipeError, OSError) as exc:
            self._pending.pop(call_id, None)
            raise errors.HalConnectionError(f"driver process pipe closed: {exc}", device=self.name) from exc
        limit = self.call_timeout if timeout is None else timeout
        try:
            async with asyncio.timeout(limit):
                reply = await fut
        except TimeoutError:
            self._pending.pop(call_id, None)
            self._hung = True
            log.error("process_host.hung", device=self.name, method=method, timeout_s=limit)
            raise errors.HalTimeoutError(f"{method}() did not return within {limit:.3f} s", device=self.name) from None
        if not reply.ok:
            raise _rebuild_error(reply.error_type, reply.error_text.split("\n", 1)[0], self.name)
        return reply.value

    def kill(self) -> None:
        """Terminate the child at once (SIGTERM, then SIGKILL). Safe to call any time."""
        proc = self._proc
        if self._loop is not None and self._conn is not None:
            try:
                self._loop.remove_reader(self._conn.fileno())
            except (ValueError, OSError, RuntimeError):
                pass
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(0.5)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._dead = True

    async def close(self, timeout: float = 2.0) -> None:
        """Ask the child to close its driver; kill it if it does not exit in time. Idempotent."""
        proc = self._proc
        if proc is None or self._conn is None:
            self.kill()
            return
        if not self._hung and proc.is_alive():
            try:
                self._conn.send(_CLOSE)
            except (BrokenPipeError, OSError):
                pass
            await asyncio.to_thread(proc.join, timeout)
        self.kill()
