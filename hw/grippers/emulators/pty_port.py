"""A pty pair in raw mode, with real pyserial on the emulator's end as well as the backend's.

The backend opens the slave side by its path (``PtyPort.path``) like any serial device. The
master side has no path (reopening ``/dev/ptmx`` makes a new pair), so :class:`MasterSerial`
runs pyserial's POSIX port on the master file descriptor we already hold. The emulator keeps a
slave descriptor of its own open so that the master never sees a hang-up while no backend has
the port open. A pty ignores the baud rate: emulators throttle themselves.
"""

from __future__ import annotations

import fcntl
import os
import tty

import serial


class MasterSerial(serial.Serial):  # type: ignore[misc]
    """pyserial's POSIX :class:`serial.Serial` on an already open file descriptor."""

    is_open: bool

    def __init__(self, fd: int, baudrate: int) -> None:
        self._held_fd = fd
        super().__init__(port=None, baudrate=baudrate)
        self.port = f"pty-master:{fd}"
        self.open()

    def open(self) -> None:
        if self.is_open:
            raise serial.SerialException("port is already open")
        os.set_blocking(self._held_fd, False)
        self.fd = self._held_fd
        self.is_open = True
        self._reconfigure_port(force_update=True)
        self.pipe_abort_read_r, self.pipe_abort_read_w = os.pipe()
        self.pipe_abort_write_r, self.pipe_abort_write_w = os.pipe()
        fcntl.fcntl(self.pipe_abort_read_r, fcntl.F_SETFL, os.O_NONBLOCK)
        fcntl.fcntl(self.pipe_abort_write_r, fcntl.F_SETFL, os.O_NONBLOCK)


class PtyPort:
    """One raw pty pair: ``path`` for the backend, ``serial`` (pyserial) for the emulator."""

    def __init__(self, baudrate: int) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave_fd: int | None = slave
        self.serial = MasterSerial(master, baudrate)

    def close(self) -> None:
        if self.serial.is_open:
            self.serial.close()
        if self._slave_fd is not None:
            os.close(self._slave_fd)
            self._slave_fd = None
