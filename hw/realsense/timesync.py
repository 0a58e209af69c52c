"""Device clock -> host clock mapping and frame-drop counting for a camera stream.

A frame's hardware timestamp is exact about *when* the sensor exposed it but on the device's
own clock; the host's receive time is on our clock but late by a transport latency that varies
from frame to frame. Over a window, the smallest ``t_receive - t_device`` is the offset of the
least-delayed frame: it is robust to latency spikes (one slow frame never raises it) and only
biased by the minimum transport latency, a constant that latency calibration measures. The
window slides so that clock drift (tens of ppm) is followed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Mapped:
    t_device: float  # s, device clock
    t_host: float  # s, host monotonic clock
    offset: float  # s, current estimate of host - device


class ClockMapper:
    """Sliding-window minimum of ``t_receive - t_device``; monotone output."""

    def __init__(self, window_s: float = 2.0, reset_jump_s: float = 1.0) -> None:
        if window_s <= 0:
            raise ValueError(f"clock-mapping window must be > 0 s, got {window_s}")
        self.window_s = window_s
        self.reset_jump_s = reset_jump_s
        self._win: deque[tuple[float, float]] = deque()  # (t_device, offset), offsets increasing
        self._last_device: float | None = None
        self._last_host: float | None = None
        self.resets = 0

    @property
    def offset(self) -> float | None:
        return self._win[0][1] if self._win else None

    def reset(self) -> None:
        self._win.clear()
        self._last_device = None
        self._last_host = None

    def update(self, t_device: float, t_receive: float) -> Mapped:
        last = self._last_device
        if last is not None and (t_device < last or t_device - last > self.reset_jump_s):
            # the device clock restarted (re-plug, playback restart) or jumped: start over
            self.resets += 1
            last_host = self._last_host
            self.reset()
            self._last_host = last_host
        sample = t_receive - t_device
        win = self._win
        while win and win[-1][1] >= sample:
            win.pop()
        win.append((t_device, sample))
        while win[0][0] < t_device - self.window_s:
            win.popleft()
        offset = win[0][1]
        t_host = t_device + offset
        if self._last_host is not None and t_host <= self._last_host:
            t_host = self._last_host + 1e-6  # never step back when the estimate drops
        self._last_device = t_device
        self._last_host = t_host
        return Mapped(t_device=t_device, t_host=t_host, offset=offset)


class DropCounter:
    """Counts frame sets that never reached us, from gaps in each stream's frame numbers.

    A frame set that arrives incomplete is not delivered and not fed here, so the next complete
    one shows it as a gap."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self.dropped = 0

    def update(self, numbers: dict[str, int]) -> int:
        """Feed the frame numbers of one delivered frame set; returns the frame sets it skipped."""
        gap = 0
        for stream, n in numbers.items():
            last = self._last.get(stream)
            if last is not None and n > last + 1:
                gap = max(gap, n - last - 1)
            self._last[stream] = n  # a smaller number is a restart: nothing is counted
        self.dropped += gap
        return gap
