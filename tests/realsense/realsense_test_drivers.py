"""Driver factories for RealSense tests; module-level so that spawn children can import them."""

from __future__ import annotations

import ctypes
from typing import Any


def hanging_driver(spec: Any, seconds: int = 30) -> Any:
    """A driver whose start never returns: libc ``sleep`` called with the GIL held, as
    ``rs.pipeline.start()`` does without a camera."""
    ctypes.PyDLL(None).sleep(seconds)
    raise RuntimeError("hanging_driver woke up")
