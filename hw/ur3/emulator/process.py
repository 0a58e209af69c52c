"""Start the UR controller emulator as a separate process and talk to its side channel.

It must be a separate process: the real ur_rtde client blocks holding the GIL while it waits
for the controller, so an in-process emulator would deadlock with it (DESIGN.md §3).
"""

from __future__ import annotations

import contextlib
import json
import selectors
import socket
import subprocess
import sys
import threading
import time
from types import TracebackType
from typing import Any, Self

import structlog

log = structlog.get_logger(__name__)


class EmulatorError(RuntimeError):
    """The emulator did not start or refused a side-channel request."""


class EmulatorProcess:
    """``with EmulatorProcess(e_series=False) as emu: emu.request("protective_stop")``."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        *,
        e_series: bool = False,
        unlock_delay_s: float = 0.0,
        extra_args: tuple[str, ...] = (),
        start_timeout_s: float = 90.0,
    ) -> None:
        self.host = host
        self.e_series = e_series
        self.unlock_delay_s = unlock_delay_s
        self.extra_args = extra_args
        self.start_timeout_s = start_timeout_s
        self.control_port = 0
        self.rate_hz = 0.0
        self._proc: subprocess.Popen[bytes] | None = None
        self._sock: socket.socket | None = None
        self._file: Any = None
        self._lock = threading.Lock()

    def start(self) -> Self:
        cmd = [
            sys.executable,
            "-m",
            "hw.ur3.emulator",
            "--host",
            self.host,
            "--control-port",
            "0",
            "--unlock-delay",
            str(self.unlock_delay_s),
            "--exit-on-stdin-eof",
            "--e-series" if self.e_series else "--cb3",
            *self.extra_args,
        ]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        line = self._read_ready_line(self.start_timeout_s)
        ready = json.loads(line)
        self.control_port = int(ready["control_port"])
        self.rate_hz = float(ready["rate_hz"])
        self._sock = socket.create_connection((self.host, self.control_port), timeout=5.0)
        self._file = self._sock.makefile("rwb")
        return self

    def _read_ready_line(self, timeout: float) -> bytes:
        proc = self._proc
        if proc is None or proc.stdout is None:
            raise EmulatorError("emulator process not started")
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        buf = b""
        try:
            while b"\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    self.stop()
                    raise EmulatorError(f"UR emulator did not report ready within {timeout:.0f} s")
                chunk = proc.stdout.read1(4096)  # type: ignore[attr-defined]
                if not chunk:
                    code = proc.wait(5.0)
                    raise EmulatorError(f"UR emulator exited with status {code} before it was ready")
                buf += chunk
        finally:
            sel.close()
        return buf.split(b"\n", 1)[0]

    def request(self, cmd: str, **kwargs: Any) -> dict[str, Any]:
        """Send one side-channel command; returns the reply (raises if it is not ok)."""
        if self._file is None:
            raise EmulatorError("emulator side channel is not connected")
        with self._lock:
            self._file.write(json.dumps({"cmd": cmd, **kwargs}).encode() + b"\n")
            self._file.flush()
            line = self._file.readline()
        if not line:
            raise EmulatorError(f"emulator closed the side channel during {cmd!r}")
        reply: dict[str, Any] = json.loads(line)
        if not reply.get("ok", False):
            raise EmulatorError(f"emulator refused {cmd!r}: {reply.get('error', reply)}")
        return reply

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def stop(self) -> None:
        """End the emulator (side-channel shutdown, then SIGTERM, then SIGKILL). Idempotent."""
        proc = self._proc
        if self._file is not None:
            with contextlib.suppress(OSError, ValueError, EmulatorError):
                self.request("shutdown")
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
        if proc is None:
            return
        self._proc = None
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        try:
            proc.wait(3.0)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(2.0)
        if proc.stdout is not None:
            proc.stdout.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
