"""A camera whose vendor call hangs while holding the GIL, hosted the way real SDKs are.

The driver lives in a :class:`hw.isolation.ProcessHost` child. After ``hang_after`` frames its
read blocks in a C call that keeps the GIL (``ctypes.PyDLL`` does not release it), as ur_rtde's
constructor and ``rs.pipeline.start()`` can. In-process, that would freeze every thread of the
service; hosted in a child, the service only sees a call that times out.
"""

from __future__ import annotations

import ctypes
import time
from typing import Any

import numpy as np

from hw.errors import HalTimeoutError
from hw.interfaces import Camera
from hw.isolation import ProcessHost
from hw.types import DeviceInfo, Extrinsics, Intrinsics, RGBDFrame


class HangingDriver:
    def __init__(self, width: int, height: int, hang_after: int) -> None:
        self.width, self.height, self.hang_after = width, height, hang_after
        self.n = 0
        self.rng = np.random.default_rng(0)

    def read(self) -> tuple[int, float, np.ndarray[Any, Any], np.ndarray[Any, Any]]:
        self.n += 1
        if self.n > self.hang_after:
            ctypes.PyDLL(None).sleep(3600)  # blocks holding the GIL
        color = self.rng.integers(0, 255, (self.height, self.width, 3), dtype=np.uint8)
        depth = np.full((self.height, self.width), 0.3, np.float32)
        return self.n, time.monotonic(), color, depth


def make_driver(width: int, height: int, hang_after: int) -> HangingDriver:
    return HangingDriver(width, height, hang_after)


class _Factory:
    def __init__(self, width: int, height: int, hang_after: int) -> None:
        self.args = (width, height, hang_after)

    def __call__(self) -> HangingDriver:
        return make_driver(*self.args)


class GilHangingCamera(Camera):
    def __init__(self, name: str, like: Camera, hang_after: int, clock: Any) -> None:
        super().__init__(name)
        self._k = like.intrinsics
        self._ext = like.extrinsics
        self._clock = clock
        self.host = ProcessHost(name, _Factory(self._k.width, self._k.height, hang_after), call_timeout=0.2)

    @property
    def serial(self) -> str:
        return "gil-hang"

    @property
    def intrinsics(self) -> Intrinsics:
        return self._k

    @property
    def extrinsics(self) -> Extrinsics:
        return self._ext

    @property
    def rate_hz(self) -> float:
        return 20.0

    @property
    def dropped_frames(self) -> int:
        return 0

    def info(self) -> DeviceInfo:
        return DeviceInfo(kind="camera", backend="test", model="GIL-hanging camera", serial="gil-hang")

    async def _open(self) -> None:
        await self.host.start()

    async def _close(self) -> None:
        await self.host.close()

    async def read(self, timeout: float) -> RGBDFrame:
        seq, _, color, depth = await self.host.call("read", timeout=min(timeout, 0.2))
        if color is None:
            raise HalTimeoutError("no frame", device=self.name)
        return RGBDFrame(seq=seq, t_host=self._clock.now(), t_device=0.0, color=color, depth=depth, serial="gil-hang")
