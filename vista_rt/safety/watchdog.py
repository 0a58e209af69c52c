"""The watchdog: latency budgets, stale inputs, device faults and guard rejections, escalated
hold -> stop -> protective stop.

Levels
------
``OK``
    Commands flow.
``HOLD``
    Transient. The service repeats the last safe target (no new motion). It clears by itself
    as soon as every condition that raised it is fine again.
``STOP``
    Latched. Servo stop of the arm; the gripper keeps its last goal (opening it would drop a
    held object) and no further command passes the guard. Only :meth:`Watchdog.clear`
    releases it.
``PROTECTIVE_STOP``
    Latched, as the UR controller's: the arm is (or must be treated as) in a protective stop;
    an operator clears it, and the service re-seeds the interpolator from the measured pose.

``level`` never decreases below a latched STOP/PROTECTIVE_STOP until an operator clears.
On entering STOP or PROTECTIVE_STOP the watchdog trips the safety guard *first* (so no
command leaves the guard after the detection, and approvals already issued are void), then
runs ``stopper(level, reason)`` within the same call that detected it: :meth:`tick` awaits it;
the synchronous reporters (:meth:`report_fault`, :meth:`heartbeat`, :meth:`input_seen`,
:meth:`report_reject`) start it at once as a task on the running loop (or, with no running
loop, leave it for the next :meth:`tick`). ``t_action`` of the event is the clock time at
which the stopper was invoked. A stopper call is bounded by ``stopper_timeout``.

Conditions and their levels
---------------------------
====================================================  =================================
Condition                                              Level
====================================================  =================================
stage duration > ``budgets.<stage>`` (one heartbeat)   HOLD (clears on a heartbeat within budget)
``overruns_before_stop`` consecutive overruns          STOP
input age > ``staleness.<input>``                      HOLD (clears when fresh again)
input frozen (same content digest for                  HOLD, and its age counts from the
``ceil(staleness.<input> * rate_hz)`` frames)          last frame whose content changed
input age > ``stale_factor_stop`` × limit              STOP
guard rejection (NaN from the policy, ...)             HOLD (clears on ``report_accept``)
``rejects_before_stop`` consecutive rejections         STOP
====================================================  =================================

Device faults (:meth:`on_device_fault`, ``hw.types.FaultKind``):

=================  ===================  ==============  ==============
FaultKind          arm                  gripper         camera / other
=================  ===================  ==============  ==============
PROTECTIVE_STOP    PROTECTIVE_STOP      PROTECTIVE_STOP PROTECTIVE_STOP
SAFETY_MODE        PROTECTIVE_STOP      PROTECTIVE_STOP PROTECTIVE_STOP
DISCONNECTED       PROTECTIVE_STOP      STOP            STOP
HARDWARE           PROTECTIVE_STOP      STOP            STOP
PROGRAM_STOPPED    STOP                 STOP            STOP
TIMEOUT            STOP                 STOP            STOP
STALE              STOP                 STOP            STOP
PROTOCOL           STOP                 STOP            STOP
=================  ===================  ==============  ==============

A hung device call surfaces as ``TIMEOUT`` (every HAL call is bounded by
``watchdog.device_timeout_s``), so a hang escalates to STOP; it never blocks this module,
which does no I/O itself.
"""

from __future__ import annotations

import asyncio
import enum
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

import structlog

from hw.types import DeviceFault, FaultKind
from vista_rt.config import RuntimeConfig
from vista_rt.safety.guard import SafetyGuard

log = structlog.get_logger(__name__)


class Level(enum.IntEnum):
    OK = 0
    HOLD = 1
    STOP = 2
    PROTECTIVE_STOP = 3


DEFAULT_FAULT_LEVELS: dict[FaultKind, Level] = {
    FaultKind.PROTECTIVE_STOP: Level.PROTECTIVE_STOP,
    FaultKind.SAFETY_MODE: Level.PROTECTIVE_STOP,
    FaultKind.DISCONNECTED: Level.STOP,
    FaultKind.HARDWARE: Level.STOP,
    FaultKind.PROGRAM_STOPPED: Level.STOP,
    FaultKind.TIMEOUT: Level.STOP,
    FaultKind.STALE: Level.STOP,
    FaultKind.PROTOCOL: Level.STOP,
}
"""Level of each fault kind for any device, unless :data:`FAULT_LEVELS` says otherwise."""

FAULT_LEVELS: dict[tuple[str, FaultKind], Level] = {
    ("arm", FaultKind.DISCONNECTED): Level.PROTECTIVE_STOP,
    ("arm", FaultKind.HARDWARE): Level.PROTECTIVE_STOP,
}
"""Per (device kind, fault kind) exceptions to :data:`DEFAULT_FAULT_LEVELS`."""


def fault_level(device_kind: str, kind: FaultKind) -> Level:
    """The level a device fault escalates to (see the table in the module docstring)."""
    return FAULT_LEVELS.get((device_kind, kind), DEFAULT_FAULT_LEVELS[kind])


# heartbeat stage name -> budgets field
_STAGE_BUDGET = {
    "capture": "camera",
    "camera": "camera",
    "perception": "perception",
    "policy": "policy",
    "command": "command",
}
_INPUTS = ("arm_state", "gripper_state", "perception")


class Clock(Protocol):
    def now(self) -> float: ...


@dataclass(slots=True)
class SafetyEvent:
    """One escalation (or a fault report). ``t_action``: when the stopper was invoked
    (STOP/PROTECTIVE_STOP), the detection time for HOLD (the service holds on its next
    command), None while a stop is still pending. ``stop_error`` is set if the stopper
    raised or timed out."""

    t_detect: float
    t_action: float | None
    level: Level
    source: str
    reason: str
    stop_error: str | None = None


@dataclass(slots=True)
class _Input:
    limit: float
    t_fresh: float  # capture time of the newest frame with new content
    t_last: float  # capture time of the newest frame
    digest: int | None = None
    repeats: int = 0
    frozen: bool = False


class Watchdog:
    def __init__(
        self,
        cfg: RuntimeConfig,
        guard: SafetyGuard,
        clock: Clock,
        stopper: Callable[[Level, str], Awaitable[None]],
        on_event: Callable[[SafetyEvent], None] | None = None,
        *,
        stopper_timeout: float | None = None,
    ) -> None:
        self.cfg = cfg
        self.guard = guard
        self.clock = clock
        self._stopper = stopper
        self._on_event = on_event
        self._stopper_timeout = stopper_timeout if stopper_timeout is not None else 4.0 * cfg.watchdog.device_timeout_s
        self._latched = Level.OK
        self._latched_reason: str | None = None
        self._holds: dict[str, str] = {}  # condition key -> reason
        self._overruns: dict[str, int] = {}
        self._rejects: dict[str, int] = {}
        self._inputs: dict[str, _Input] = {}
        self._device_kinds: dict[str, str] = {}
        self._events: list[SafetyEvent] = []
        self._pending: list[SafetyEvent] = []  # stops detected with no running loop
        self._tasks: set[asyncio.Task[None]] = set()

    # ------------------------------------------------------------------ accessors
    @property
    def level(self) -> Level:
        if self._latched > Level.OK:
            return self._latched
        return Level.HOLD if self._holds else Level.OK

    @property
    def latched_reason(self) -> str | None:
        return self._latched_reason

    @property
    def hold_reasons(self) -> tuple[str, ...]:
        return tuple(self._holds.values())

    @property
    def hold_keys(self) -> tuple[str, ...]:
        """Active hold conditions as ``kind:source`` (``reject:policy``, ``stale:camera.wrist``...)."""
        return tuple(self._holds)

    @property
    def events(self) -> tuple[SafetyEvent, ...]:
        return tuple(self._events)

    @property
    def last_event(self) -> SafetyEvent | None:
        return self._events[-1] if self._events else None

    @property
    def stop_pending(self) -> bool:
        """A stop was detected whose stopper has not finished yet."""
        return bool(self._pending) or any(not t.done() for t in self._tasks)

    async def wait_stopped(self) -> None:
        """Run pending stoppers and wait for the ones in flight (service shutdown, tests)."""
        await self._run_pending()
        while self._tasks:
            await asyncio.gather(*list(self._tasks), return_exceptions=True)

    # ------------------------------------------------------------------ inputs
    def _input_limit(self, name: str) -> float:
        st = self.cfg.staleness
        if name.startswith("camera.") or name == "camera":
            return st.camera
        if name in _INPUTS:
            return float(getattr(st, name))
        raise ValueError(f"unknown watchdog input {name!r}; expected 'camera.<role>' or one of {list(_INPUTS)}")

    def expect_input(self, name: str, since: float) -> None:
        """Start watching ``name`` as if it had last delivered at ``since``: an input that never
        delivers becomes stale instead of going unnoticed."""
        limit = self._input_limit(name)
        if name not in self._inputs:
            self._inputs[name] = _Input(limit=limit, t_fresh=since, t_last=since)

    def input_seen(self, name: str, t_capture: float, content_digest: int | None = None) -> None:
        """An input delivered data captured at ``t_capture`` (runtime clock)."""
        inp = self._inputs.get(name)
        if inp is None:
            inp = _Input(limit=self._input_limit(name), t_fresh=t_capture, t_last=t_capture)
            self._inputs[name] = inp
        if content_digest is not None and inp.digest is not None and content_digest == inp.digest:
            inp.repeats += 1
            inp.t_last = max(inp.t_last, t_capture)
            n_frozen = max(1, math.ceil(inp.limit * self.cfg.rate_hz - 1e-9))
            if inp.repeats >= n_frozen and not inp.frozen:
                inp.frozen = True
                self._hold(
                    f"stale:{name}",
                    name,
                    f"input {name} frozen: same content for {inp.repeats} consecutive frames",
                )
            return
        inp.digest = content_digest
        inp.repeats = 0
        inp.frozen = False
        inp.t_fresh = max(inp.t_fresh, t_capture)
        inp.t_last = max(inp.t_last, t_capture)

    def _check_inputs(self, now: float) -> Level:
        worst = Level.OK
        factor = self.cfg.watchdog.stale_factor_stop
        for name, inp in self._inputs.items():
            age = now - inp.t_fresh
            key = f"stale:{name}"
            if age > factor * inp.limit:
                what = "frozen" if inp.frozen else "stale"
                self._escalate(
                    Level.STOP,
                    name,
                    f"input {name} {what} for {age * 1e3:.1f} ms (stop limit {factor * inp.limit * 1e3:.1f} ms)",
                    awaited=True,
                )
                worst = Level.STOP
            elif age > inp.limit or inp.frozen:
                what = "frozen" if inp.frozen else "stale"
                self._hold(key, name, f"input {name} {what}: age {age * 1e3:.1f} ms > {inp.limit * 1e3:.1f} ms")
                worst = max(worst, Level.HOLD)
            else:
                self._release(key)
        return worst

    # ------------------------------------------------------------------ stages
    def heartbeat(self, stage: str, duration: float) -> None:
        """Stage ``stage`` finished a cycle that took ``duration`` seconds."""
        field = _STAGE_BUDGET.get(stage)
        if field is None:
            raise ValueError(f"unknown stage {stage!r} for the watchdog; expected one of {sorted(_STAGE_BUDGET)}")
        budget = float(getattr(self.cfg.budgets, field))
        key = f"overrun:{stage}"
        if math.isfinite(duration) and duration <= budget:
            self._overruns[stage] = 0
            self._release(key)
            return
        n = self._overruns.get(stage, 0) + 1
        self._overruns[stage] = n
        reason = f"stage {stage} took {duration * 1e3:.1f} ms > budget {budget * 1e3:.1f} ms ({n} in a row)"
        limit = self.cfg.watchdog.overruns_before_stop
        if n >= limit:
            self._escalate(Level.STOP, stage, reason)
        else:
            self._hold(key, stage, reason, always=True)

    # ------------------------------------------------------------------ guard verdicts
    def report_reject(self, source: str, reason: str) -> None:
        n = self._rejects.get(source, 0) + 1
        self._rejects[source] = n
        msg = f"{source} command rejected by the guard ({n} in a row): {reason}"
        if n >= self.cfg.watchdog.rejects_before_stop:
            self._escalate(Level.STOP, source, msg)
        else:
            self._hold(f"reject:{source}", source, msg, always=True)

    def report_accept(self, source: str) -> None:
        self._rejects[source] = 0
        self._release(f"reject:{source}")

    # ------------------------------------------------------------------ faults
    def report_fault(self, source: str, kind: str, detail: str, level: Level) -> None:
        """Immediate escalation to ``level``.

        STOP and PROTECTIVE_STOP latch. A HOLD fault is a transient condition that lasts until
        the same ``(source, kind)`` is reported again with ``Level.OK``.
        """
        reason = f"{source} fault {kind}: {detail}" if detail else f"{source} fault {kind}"
        key = f"fault:{source}:{kind}"
        if level >= Level.STOP:
            self._escalate(level, source, reason)
        elif level == Level.HOLD:
            self._hold(key, source, reason, always=True)
        else:
            self._release(key)

    def notice(self, source: str, reason: str) -> None:
        """Record a condition that needs no escalation (level OK), e.g. the vision tracker
        entering DEGRADED: the gate already drives c_t to the neutral embedding."""
        now = self.clock.now()
        self._record(SafetyEvent(t_detect=now, t_action=None, level=Level.OK, source=source, reason=reason))

    def watch_device(self, name: str, device_kind: str) -> None:
        """Record a device's kind ("arm", "gripper", "camera") for the fault table."""
        self._device_kinds[name] = device_kind

    def on_device_fault(self, fault: DeviceFault) -> None:
        """Callback for ``Device.subscribe_faults`` (runs on the event-loop thread)."""
        device_kind = self._device_kinds.get(fault.device, fault.device.split(".")[0])
        self.report_fault(fault.device, fault.kind.value, fault.detail, fault_level(device_kind, fault.kind))

    # ------------------------------------------------------------------ tick
    async def tick(self) -> Level:
        """Once per runtime tick: staleness checks, HOLD release, pending escalations."""
        now = self.clock.now()
        self._check_inputs(now)
        await self._run_pending()
        return self.level

    # ------------------------------------------------------------------ operator
    def clear(self, operator: str) -> bool:
        """Operator action: clear the guard, then the latch. True when back at OK/HOLD.

        Refused (False) while a stopper is still running: the stop must complete first.
        """
        if self.stop_pending:
            log.warning("watchdog.clear_refused", operator=operator, reason="stop still in progress")
            return False
        self.guard.clear(operator)
        if self.guard.tripped:
            return False
        log.warning("watchdog.clear", operator=operator, safety_level=self._latched.name, reason=self._latched_reason)
        self._latched = Level.OK
        self._latched_reason = None
        self._holds.clear()
        self._overruns.clear()
        self._rejects.clear()
        now = self.clock.now()
        for inp in self._inputs.values():
            # restart freshness: the inputs get one limit's worth of time to deliver again
            inp.t_fresh = max(inp.t_fresh, now)
            inp.repeats = 0
            inp.frozen = False
        return True

    # ------------------------------------------------------------------ internals
    def _record(self, ev: SafetyEvent) -> None:
        self._events.append(ev)
        emit = log.error if ev.level >= Level.STOP else log.warning
        emit(
            "watchdog.event",
            safety_level=ev.level.name,
            source=ev.source,
            reason=ev.reason,
            t_detect=ev.t_detect,
            t_action=ev.t_action,
        )
        if self._on_event is not None:
            try:
                self._on_event(ev)
            except Exception:
                log.exception("watchdog.on_event_failed", source=ev.source)

    def _hold(self, key: str, source: str, reason: str, *, always: bool = False) -> None:
        """Raise a HOLD condition; an event is recorded when it is new (or ``always``)."""
        new = key not in self._holds
        self._holds[key] = reason
        if new or always:
            now = self.clock.now()
            self._record(SafetyEvent(t_detect=now, t_action=now, level=Level.HOLD, source=source, reason=reason))

    def _release(self, key: str) -> None:
        if self._holds.pop(key, None) is not None:
            log.info("watchdog.hold_released", condition=key)

    def _escalate(self, level: Level, source: str, reason: str, *, awaited: bool = False) -> None:
        """Enter STOP/PROTECTIVE_STOP: trip the guard now, then start the stopper."""
        now = self.clock.now()
        if level <= self._latched:
            return  # already latched at this level or higher; the stopper already ran
        self.guard.trip(reason)
        self._latched = level
        self._latched_reason = reason
        ev = SafetyEvent(t_detect=now, t_action=None, level=level, source=source, reason=reason)
        self._record(ev)
        if awaited:
            self._pending.append(ev)  # tick() awaits it right after the checks
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            self._pending.append(ev)
            return
        task = loop.create_task(self._invoke_stopper(ev), name=f"watchdog-stop-{level.name.lower()}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _run_pending(self) -> None:
        while self._pending:
            ev = self._pending.pop(0)
            await self._invoke_stopper(ev)

    async def _invoke_stopper(self, ev: SafetyEvent) -> None:
        ev.t_action = self.clock.now()
        try:
            async with asyncio.timeout(self._stopper_timeout):
                await self._stopper(ev.level, ev.reason)
        except TimeoutError:
            ev.stop_error = f"stopper did not finish within {self._stopper_timeout:.3f} s"
            log.error(
                "watchdog.stopper_timeout", safety_level=ev.level.name, reason=ev.reason, timeout=self._stopper_timeout
            )
        except asyncio.CancelledError:
            ev.stop_error = "stopper cancelled"
            raise
        except Exception as exc:
            ev.stop_error = f"stopper raised {type(exc).__name__}: {exc}"
            log.exception("watchdog.stopper_failed", safety_level=ev.level.name, reason=ev.reason)
        else:
            log.warning("watchdog.stopped", safety_level=ev.level.name, reason=ev.reason, t_action=ev.t_action)
