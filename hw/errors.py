"""One error root for the HAL.

Every subclass also inherits the builtin that fits, so callers can catch either
``HalError`` or the builtin (``TimeoutError``, ``ConnectionError`` ...), as python-can does.
"""

from __future__ import annotations


class HalError(Exception):
    """Root of every error raised by a HAL backend."""

    def __init__(self, message: str, *, device: str | None = None) -> None:
        self.device = device
        super().__init__(f"{device}: {message}" if device else message)


class HalTimeoutError(HalError, TimeoutError):
    """A device did not answer within its deadline (it may be hung)."""


class HalConnectionError(HalError, ConnectionError):
    """The link to a device is down or could not be opened."""


class HalConfigError(HalError, ValueError):
    """A backend was configured with values it cannot use."""


class BackendUnavailableError(HalError, ImportError):
    """A backend was chosen whose optional SDK is not installed."""


class DeviceFaultError(HalError, RuntimeError):
    """The device reports a fault (hardware error bit, bad frame, ...)."""


class ProtocolError(DeviceFaultError):
    """Bytes from a device did not parse (bad CRC, bad header, truncated frame)."""


class ProtectiveStopError(HalError, RuntimeError):
    """The arm is in a protective stop; it refuses motion until an operator clears it."""


class NotApprovedError(HalError, PermissionError):
    """A command reached a device without passing the safety guard."""


class DeviceClosedError(HalError, RuntimeError):
    """The device was used before ``open()`` or after ``close()``."""
