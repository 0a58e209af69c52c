"""The shell both serial grippers share: owner-thread link, status poll, staleness, fault push.

A subclass implements the device on the owner thread (``_device_open``, ``_read_status``,
``_device_move``, ``_device_stop``, ``_device_clear_fault``, ``_device_close``); every coroutine
here only awaits futures from that thread, each bounded by a deadline.

The status poll runs every ``poll_period_s`` on the owner thread (one attempt per poll: the
next poll is the retry) and replaces the latest-state slot. :meth:`read_state` returns that
slot without waiting. When it is older than ``stale_after_s`` (one reply timeout plus two poll
periods, at least ``STALE_PERIODS`` periods) the returned state says
``GripperFault.COMMUNICATION`` and a ``FaultKind.TIMEOUT`` fault is pushed once (re-armed by the
next fresh status); a device hardware fault is pushed as ``FaultKind.HARDWARE`` when it first
appears.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import dataclasses
import math
import time

import structlog

from hw.commands import Approved, require_approved
from hw.errors import DeviceClosedError, DeviceFaultError, HalError
from hw.grippers.serial_link import SerialLink
from hw.interfaces import Gripper
from hw.registry import Clock
from hw.types import DeviceFault, FaultKind, GripperCommand, GripperFault, GripperState

log = structlog.get_logger(__name__)

STALE_PERIODS = 4
MIN_POLL_PERIOD_S = 0.01  # 100 Hz
MAX_POLL_PERIOD_S = 0.02  # 50 Hz
JOB_MARGIN_S = 0.1


def poll_period_for(link_seconds: float) -> float:
    """A poll period that leaves the bus at most ~40 % busy with polling, within 50..100 Hz."""
    return min(MAX_POLL_PERIOD_S, max(MIN_POLL_PERIOD_S, 2.5 * link_seconds))


class PolledSerialGripper(Gripper):
    backend = "serial"

    def __init__(
        self,
        name: str,
        *,
        port: str,
        baudrate: int,
        timeout_s: float,
        retries: int,
        clock: Clock,
        width_range: tuple[float, float],
        max_speed: float,
        max_force: float,
        poll_period_s: float,
    ) -> None:
        super().__init__(name)
        self._clock = clock
        self._width_range = width_range
        self._max_speed = max_speed
        self._max_force = max_force
        self._link = SerialLink(
            name,
            port,
            baudrate,
            timeout_s=timeout_s,
            retries=retries,
            poll=self._poll_once,
            poll_period_s=poll_period_s,
        )
        # Stale: no status within one reply timeout plus two poll periods (and at least
        # STALE_PERIODS periods), so that a slow but valid reply is not taken for a dead device.
        self.stale_after_s = max(STALE_PERIODS * poll_period_s, timeout_s + 2 * poll_period_s)
        # (state, time.monotonic() when it arrived): one reference, swapped whole by the owner thread
        self._slot: tuple[GripperState, float] | None = None
        self._last_error = ""
        self._stale_pushed = False
        self._pushed_fault = GripperFault.NONE
        self._quiet = 0  # > 0 while clear_fault runs: staleness is expected, not pushed
        self._ready = False
        self._monitor: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------ device hooks
    @abc.abstractmethod
    def _device_open(self) -> None:
        """Bring the device into service (owner thread)."""

    @abc.abstractmethod
    def _read_status(self, retries: int | None) -> GripperState:
        """One status poll (owner thread); ``t_host`` from the clock. ``retries=None``: the
        configured retries; the periodic poll passes 0 (its next period is the retry)."""

    @abc.abstractmethod
    def _device_move(self, width: float, speed: float, force: float) -> None: ...

    @abc.abstractmethod
    def _device_stop(self) -> None: ...

    @abc.abstractmethod
    def _device_clear_fault(self) -> None: ...

    def _device_close(self) -> None:
        """Leave the device safe before the port closes (owner thread)."""

    def _transactions_per_move(self) -> int:
        return 2

    def _open_budget_s(self) -> float:
        return self._job_budget(12)

    def _clear_budget_s(self) -> float:
        return self._job_budget(12) + 2.0

    # ------------------------------------------------------------------ contract
    @property
    def width_range(self) -> tuple[float, float]:
        return self._width_range

    @property
    def max_speed(self) -> float:
        return self._max_speed

    @property
    def max_force(self) -> float:
        return self._max_force

    @property
    def link(self) -> SerialLink:
        return self._link

    async def _open(self) -> None:
        self._link.start()
        try:
            await self._link.call(self._open_job, what="open", timeout=self._open_budget_s())
        except BaseException:
            await self._link.aclose()
            raise
        self._link.set_polling(True)
        self._monitor = asyncio.create_task(self._watch(), name=f"{self.name}-staleness")

    async def _close(self) -> None:
        monitor, self._monitor = self._monitor, None
        if monitor is not None:
            monitor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await monitor
        self._link.set_polling(False)
        if self._ready:
            try:
                await self._link.call(self._close_job, what="close", timeout=self._job_budget(2))
            except HalError as exc:
                log.warning("gripper close could not reach the device", device=self.name, error=str(exc))
        await self._link.aclose()

    async def read_state(self) -> GripperState:
        """The latest polled state (never waits); COMMUNICATION fault once it is stale."""
        if not self.is_open:
            raise DeviceClosedError("device is not open", device=self.name)
        slot = self._slot
        if slot is None:
            raise DeviceClosedError("no status polled yet", device=self.name)
        state, at = slot
        age = time.monotonic() - at
        if age > self.stale_after_s:
            self._push_stale(age)
            return dataclasses.replace(
                state, fault=GripperFault.COMMUNICATION, fault_detail=self._stale_detail(age), moving=False
            )
        return state

    async def move(self, command: Approved[GripperCommand]) -> None:
        cmd = require_approved(command, GripperCommand, self.name)
        self._check_open()
        for label, value in (("width", cmd.width), ("speed", cmd.speed), ("force", cmd.force)):
            if not math.isfinite(value):
                raise ValueError(f"{self.name}: gripper command {label} is {value}; expected a finite number")
        self._refuse_if_faulted()
        lo, hi = self._width_range
        width = min(hi, max(lo, cmd.width))
        speed = min(self._max_speed, max(0.0, cmd.speed))
        force = min(self._max_force, max(0.0, cmd.force))
        await self._link.call(
            lambda: self._device_move(width, speed, force),
            what="move",
            timeout=self._job_budget(self._transactions_per_move()),
        )

    async def stop(self) -> None:
        self._check_open()
        await self._link.call(self._device_stop, what="stop", timeout=self._job_budget(2))

    async def clear_fault(self) -> None:
        self._check_open()
        self._quiet += 1
        try:
            await self._link.call(self._device_clear_fault, what="clear_fault", timeout=self._clear_budget_s())
        finally:
            self._quiet -= 1
        self._pushed_fault = GripperFault.NONE

    # ------------------------------------------------------------------ helpers
    def _job_budget(self, transactions: int) -> float:
        """Deadline of a job: its transactions with every retry, behind one poll, plus margin."""
        link = self._link
        per_attempt = link.timeout_s + link.wire_time(64)
        return (transactions * (link.retries + 1) + 1) * per_attempt + JOB_MARGIN_S

    def _refuse_if_faulted(self) -> None:
        state = self._slot[0] if self._slot is not None else None
        if state is not None and state.fault not in (GripperFault.NONE, GripperFault.COMMUNICATION):
            raise DeviceFaultError(
                f"gripper reports {state.fault.name.lower()} ({state.fault_detail}); call clear_fault() first",
                device=self.name,
            )

    def _stale_detail(self, age: float) -> str:
        why = f": {self._last_error}" if self._last_error else ""
        return f"no status for {age * 1000:.0f} ms{why}"

    def _push_stale(self, age: float) -> None:
        if self._stale_pushed or self._quiet:
            return
        self._stale_pushed = True
        detail = self._stale_detail(age)
        log.warning("gripper status is stale", device=self.name, detail=detail)
        self._emit_fault(DeviceFault(self.name, FaultKind.TIMEOUT, detail, self._clock.now()))

    async def _watch(self) -> None:
        period = self.stale_after_s / 2
        while True:
            await asyncio.sleep(period)
            slot = self._slot
            if slot is None:
                continue
            age = time.monotonic() - slot[1]
            if age > self.stale_after_s:
                self._push_stale(age)

    def _open_job(self) -> None:
        self._link.open_port()
        self._device_open()
        self._ready = True
        self._publish(self._read_status(None))

    def _close_job(self) -> None:
        self._device_close()

    def _poll_once(self) -> None:
        try:
            state = self._read_status(0)
        except HalError as exc:
            self._last_error = str(exc)
            raise
        self._publish(state)

    def _publish(self, state: GripperState) -> None:
        self._slot = (state, time.monotonic())
        self._last_error = ""
        self._stale_pushed = False
        if state.fault == GripperFault.NONE:
            self._pushed_fault = GripperFault.NONE
        elif state.fault != self._pushed_fault:
            self._pushed_fault = state.fault
            log.warning("gripper fault", device=self.name, fault=state.fault.name, detail=state.fault_detail)
            self._emit_fault(DeviceFault(self.name, FaultKind.HARDWARE, state.fault_detail, state.t_host))
