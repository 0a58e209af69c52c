"""Run an emulator on a fresh pty, in a thread of this process or in a child process.

A child process (:class:`EmulatorProcess`, started with ``spawn``) keeps the emulator's timing
independent of the GIL of the process under test, as a real device is; a thread
(:class:`EmulatorThread`) starts faster and gives direct access to the emulator object. Both
expose ``port`` (the pty path a backend opens) and ``call(method, *args)`` to the emulator's
public control methods (``inject``, ``clear_faults``, ``send_garbage``, ``snapshot``, and each
emulator's own, e.g. ``set_object``).
"""

from __future__ import annotations

import abc
import multiprocessing as mp
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from types import TracebackType
from typing import Any, Self

from hw.grippers.emulators.pty_port import PtyPort
from hw.grippers.emulators.serve import Emulator


class EmulatorHandle(abc.ABC):
    port: str

    @abc.abstractmethod
    def call(self, method: str, *args: Any) -> Any: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def inject(self, kind: str, count: int = -1) -> None:
        self.call("inject", kind, count)

    def clear_faults(self) -> None:
        self.call("clear_faults")

    def send_garbage(self, n: int) -> None:
        self.call("send_garbage", n)

    def snapshot(self) -> dict[str, Any]:
        out: dict[str, Any] = self.call("snapshot")
        return out

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _check_method(method: str) -> None:
    if not method or method.startswith("_"):
        raise ValueError(f"emulator control method {method!r} is not public")


class EmulatorThread(EmulatorHandle):
    def __init__(self, emulator: Emulator[Any]) -> None:
        self.emulator = emulator
        self._pty = PtyPort(emulator.baudrate)
        self.port = self._pty.path
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=emulator.serve, args=(self._pty.serial, self._stop), name="emulator", daemon=True
        )
        self._thread.start()

    def call(self, method: str, *args: Any) -> Any:
        _check_method(method)
        return getattr(self.emulator, method)(*args)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._pty.close()


def _child_main(conn: Connection, factory: Callable[..., Emulator[Any]], kwargs: dict[str, Any]) -> None:
    emulator = factory(**kwargs)
    pty = PtyPort(emulator.baudrate)
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(pty.serial, stop), name="emulator", daemon=True)
    thread.start()
    conn.send(pty.path)
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            if msg is None:
                break
            method, args = msg
            try:
                _check_method(method)
                conn.send((True, getattr(emulator, method)(*args)))
            except Exception as exc:
                conn.send((False, f"{type(exc).__name__}: {exc}"))
    finally:
        stop.set()
        thread.join(timeout=1.0)
        pty.close()


class EmulatorProcess(EmulatorHandle):
    """``EmulatorProcess(DynamixelEmulator, baudrate=57600)``: factory and kwargs must pickle."""

    def __init__(self, factory: Callable[..., Emulator[Any]], *, start_timeout: float = 20.0, **kwargs: Any) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._lock = threading.Lock()
        self._proc = ctx.Process(target=_child_main, args=(child, factory, kwargs), name="emulator", daemon=True)
        self._proc.start()
        child.close()
        self._closed = False
        if not self._conn.poll(start_timeout):
            self._kill()
            raise RuntimeError(f"emulator process did not start within {start_timeout:.0f} s")
        try:
            self.port = str(self._conn.recv())
        except EOFError as exc:
            self._kill()
            raise RuntimeError("emulator process exited during start-up") from exc

    def call(self, method: str, *args: Any, timeout: float = 5.0) -> Any:
        _check_method(method)
        with self._lock:
            if self._closed:
                raise RuntimeError("emulator process is closed")
            self._conn.send((method, args))
            if not self._conn.poll(timeout):
                raise TimeoutError(f"emulator did not answer {method} within {timeout:.1f} s")
            ok, value = self._conn.recv()
        if not ok:
            raise RuntimeError(f"emulator {method} failed: {value}")
        return value

    def _kill(self) -> None:
        self._closed = True
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._conn.close()

    def close(self) -> None:
        if self._closed:
            return
        with self._lock:
            try:
                self._conn.send(None)
            except (OSError, ValueError):
                pass
        self._proc.join(timeout=2.0)
        self._kill()
