"""Watchdog: budgets, staleness, frozen streams, faults, rejections and the escalation latch."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
import pytest

from hw.types import ArmLimits, DeviceFault, FaultKind, GripperState, Waypoint
from vista_rt.config import RuntimeConfig, SafetyConfig
from vista_rt.safety.guard import SafetyGuard
from vista_rt.safety.watchdog import DEFAULT_FAULT_LEVELS, Level, SafetyEvent, Watchdog, fault_level

from .test_guard import HOME, arm_state

CFG = RuntimeConfig()
LIMIT_CAM = CFG.staleness.camera
FACTOR = CFG.watchdog.stale_factor_stop


class ManualClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


class Rig:
    """A watchdog with a real guard and a stopper that records what it saw."""

    def __init__(self, stopper: Callable[[Level, str], Coroutine[Any, Any, None]] | None = None) -> None:
        self.clock = ManualClock(10.0)
        self.guard = SafetyGuard(SafetyConfig(), ArmLimits(), (0.0, 0.085), 0.1, 40.0)
        self.calls: list[tuple[Level, str, float, bool]] = []
        self.seen: list[SafetyEvent] = []
        self.wd = Watchdog(CFG, self.guard, self.clock, stopper or self._stop, on_event=self.seen.append)

    async def _stop(self, level: Level, reason: str) -> None:
        # record whether the guard was already tripped when the stopper ran
        self.calls.append((level, reason, self.clock.now(), self.guard.tripped))

    def arm_ok(self) -> bool:
        return self.guard.approve_arm([Waypoint(self.clock.t + 0.1, HOME)], arm_state(HOME), self.clock.t).ok


def run(coro: Coroutine[Any, Any, None]) -> None:
    asyncio.run(coro)


# --------------------------------------------------------------------------- budgets


def test_overrun_holds_then_clears_then_stops_after_consecutive() -> None:
    async def main() -> None:
        r = Rig()
        budget = CFG.budgets.perception
        r.wd.heartbeat("perception", budget * 0.5)
        assert r.wd.level == Level.OK
        r.wd.heartbeat("perception", budget * 1.5)
        assert r.wd.level == Level.HOLD and r.wd.last_event is not None
        assert r.wd.last_event.level == Level.HOLD and r.wd.last_event.source == "perception"
        assert r.arm_ok()  # HOLD does not trip the guard
        r.wd.heartbeat("perception", budget * 0.9)
        assert r.wd.level == Level.OK
        for _ in range(CFG.watchdog.overruns_before_stop - 1):
            r.wd.heartbeat("perception", budget * 2)
            assert r.wd.level == Level.HOLD
        r.wd.heartbeat("perception", budget * 2)
        assert r.wd.level == Level.STOP and r.guard.tripped
        assert not r.arm_ok()  # synchronously: nothing leaves the guard after the detection
        await r.wd.wait_stopped()
        assert [c[0] for c in r.calls] == [Level.STOP]
        assert r.calls[0][3] is True  # guard tripped before the stopper ran
        ev = r.wd.last_event
        assert ev is not None and ev.level == Level.STOP and ev.t_action == r.clock.t
        r.wd.heartbeat("perception", 0.0)
        assert r.wd.level == Level.STOP  # latched

    run(main())


def test_capture_stage_uses_camera_budget_and_unknown_stage_fails() -> None:
    r = Rig()
    r.wd.heartbeat("capture", CFG.budgets.camera * 0.99)
    assert r.wd.level == Level.OK
    r.wd.heartbeat("capture", CFG.budgets.camera * 1.01)
    assert r.wd.level == Level.HOLD
    with pytest.raises(ValueError, match="unknown stage"):
        r.wd.heartbeat("recorder", 0.0)


# --------------------------------------------------------------------------- staleness


def test_stale_input_hold_then_fresh_then_stop_latched() -> None:
    async def main() -> None:
        r = Rig()
        r.wd.input_seen("camera.wrist", r.clock.t)
        r.clock.t += LIMIT_CAM * 0.9
        assert await r.wd.tick() == Level.OK
        r.clock.t += LIMIT_CAM * 0.2
        assert await r.wd.tick() == Level.HOLD
        assert "camera.wrist" in r.wd.hold_reasons[0]
        r.wd.input_seen("camera.wrist", r.clock.t)
        assert await r.wd.tick() == Level.OK
        r.clock.t += LIMIT_CAM * FACTOR * 1.01
        assert await r.wd.tick() == Level.STOP
        # the stopper ran inside that tick() call, after the trip
        assert len(r.calls) == 1 and r.calls[0][0] == Level.STOP and r.calls[0][3]
        assert not r.wd.stop_pending
        r.wd.input_seen("camera.wrist", r.clock.t)
        assert await r.wd.tick() == Level.STOP
        assert len(r.calls) == 1  # no second stop for the same level

    run(main())


def test_each_input_has_its_own_limit() -> None:
    async def main() -> None:
        r = Rig()
        t0 = r.clock.t
        for name in ("arm_state", "gripper_state", "perception", "camera.global"):
            r.wd.input_seen(name, t0)
        r.clock.t = t0 + CFG.staleness.arm_state * 1.1  # only arm_state is stale
        assert await r.wd.tick() == Level.HOLD
        assert len(r.wd.hold_reasons) == 1 and "arm_state" in r.wd.hold_reasons[0]
        with pytest.raises(ValueError, match="unknown watchdog input"):
            r.wd.input_seen("lidar", t0)

    run(main())


def test_expected_input_that_never_arrives_goes_stale() -> None:
    async def main() -> None:
        r = Rig()
        r.wd.expect_input("camera.global", since=r.clock.t)
        r.clock.t += LIMIT_CAM * FACTOR + 0.01
        assert await r.wd.tick() == Level.STOP

    run(main())


def test_frozen_stream_counts_as_stale_although_timestamps_advance() -> None:
    async def main() -> None:
        r = Rig()
        n_frozen = math.ceil(LIMIT_CAM * CFG.rate_hz - 1e-9)
        dt = CFG.period
        r.wd.input_seen("camera.wrist", r.clock.t, content_digest=1)
        for i in range(1, n_frozen):
            r.clock.t += dt
            r.wd.input_seen("camera.wrist", r.clock.t, content_digest=1)
            assert await r.wd.tick() == Level.OK, i
        r.clock.t += dt
        r.wd.input_seen("camera.wrist", r.clock.t, content_digest=1)
        assert r.wd.level == Level.HOLD and "frozen" in r.wd.hold_reasons[0]
        # new content releases the hold
        r.clock.t += dt
        r.wd.input_seen("camera.wrist", r.clock.t, content_digest=2)
        assert await r.wd.tick() == Level.OK
        # frozen long enough -> stop, even though every frame is "new" by timestamp
        while r.clock.t < 20.0 and r.wd.level < Level.STOP:
            r.clock.t += dt
            r.wd.input_seen("camera.wrist", r.clock.t, content_digest=2)
            await r.wd.tick()
        assert r.wd.level == Level.STOP
        ev = r.wd.last_event
        assert ev is not None and "frozen" in ev.reason

    run(main())


# --------------------------------------------------------------------------- faults


def test_report_fault_schedules_stopper_at_once() -> None:
    async def main() -> None:
        r = Rig()
        r.wd.report_fault("arm", "protective_stop", "contact force", Level.PROTECTIVE_STOP)
        assert r.guard.tripped and not r.arm_ok()
        assert r.wd.stop_pending and r.wd.level == Level.PROTECTIVE_STOP
        await asyncio.sleep(0)  # the task runs on the next loop iteration, no tick needed
        assert [c[0] for c in r.calls] == [Level.PROTECTIVE_STOP] and r.calls[0][3]
        await r.wd.wait_stopped()
        assert not r.wd.stop_pending
        # a lower level later neither lowers the latch nor stops again
        r.wd.report_fault("gripper", "timeout", "", Level.STOP)
        await r.wd.wait_stopped()
        assert r.wd.level == Level.PROTECTIVE_STOP and len(r.calls) == 1

    run(main())


def test_stop_escalates_to_protective_stop() -> None:
    async def main() -> None:
        r = Rig()
        r.wd.report_fault("gripper", "timeout", "no reply", Level.STOP)
        await r.wd.wait_stopped()
        r.wd.report_fault("arm", "protective_stop", "", Level.PROTECTIVE_STOP)
        await r.wd.wait_stopped()
        assert [c[0] for c in r.calls] == [Level.STOP, Level.PROTECTIVE_STOP]
        assert r.wd.level == Level.PROTECTIVE_STOP
        assert [e.level for e in r.seen] == [Level.STOP, Level.PROTECTIVE_STOP]
        assert all(e.t_action is not None for e in r.seen)

    run(main())


def test_report_fault_without_loop_is_performed_by_next_tick() -> None:
    r = Rig()
    r.wd.report_fault("arm", "disconnected", "", Level.PROTECTIVE_STOP)
    assert r.guard.tripped and r.wd.stop_pending and r.calls == []
    asyncio.run(r.wd.tick())
    assert [c[0] for c in r.calls] == [Level.PROTECTIVE_STOP] and not r.wd.stop_pending


def test_hold_fault_is_transient() -> None:
    r = Rig()
    r.wd.report_fault("camera.wrist", "dropped", "frame dropped", Level.HOLD)
    assert r.wd.level == Level.HOLD
    r.wd.report_fault("camera.wrist", "dropped", "", Level.OK)
    assert r.wd.level == Level.OK


@pytest.mark.parametrize(
    ("device", "kind", "fault", "level"),
    [
        ("arm", "arm", FaultKind.PROTECTIVE_STOP, Level.PROTECTIVE_STOP),
        ("arm", "arm", FaultKind.DISCONNECTED, Level.PROTECTIVE_STOP),
        ("arm", "arm", FaultKind.TIMEOUT, Level.STOP),
        ("arm", "arm", FaultKind.PROGRAM_STOPPED, Level.STOP),
        ("gripper", "gripper", FaultKind.TIMEOUT, Level.STOP),
        ("gripper", "gripper", FaultKind.DISCONNECTED, Level.STOP),
        ("wrist_cam", "camera", FaultKind.STALE, Level.STOP),
    ],
)
def test_device_fault_mapping(device: str, kind: str, fault: FaultKind, level: Level) -> None:
    assert fault_level(kind, fault) == level
    r = Rig()
    r.wd.watch_device(device, kind)
    r.wd.on_device_fault(DeviceFault(device=device, kind=fault, detail="x", t_host=0.0))
    assert r.wd.level == level and r.guard.tripped
    asyncio.run(r.wd.tick())
    assert r.calls[0][0] == level


def test_every_fault_kind_has_a_level() -> None:
    assert set(DEFAULT_FAULT_LEVELS) == set(FaultKind)
    assert all(fault_level(k, f) >= Level.STOP for k in ("arm", "gripper", "camera") for f in FaultKind)


# --------------------------------------------------------------------------- rejections


def test_rejects_hold_then_stop_and_accept_resets() -> None:
    async def main() -> None:
        r = Rig()
        n = CFG.watchdog.rejects_before_stop
        for _ in range(n - 1):
            r.wd.report_reject("policy", "non-finite waypoint time or pose")
        assert r.wd.level == Level.HOLD
        r.wd.report_accept("policy")
        assert r.wd.level == Level.OK
        for _ in range(n):
            r.wd.report_reject("policy", "non-finite waypoint time or pose")
        assert r.wd.level == Level.STOP
        await r.wd.wait_stopped()
        assert r.calls[0][0] == Level.STOP

    run(main())


def test_nan_policy_reaches_stop_through_guard_and_watchdog() -> None:
    async def main() -> None:
        r = Rig()
        bad = np.full(6, np.nan)
        for _ in range(CFG.watchdog.rejects_before_stop):
            v = r.guard.approve_arm([Waypoint(r.clock.t + 0.1, bad)], arm_state(HOME), r.clock.t)
            assert v.reject is not None
            r.wd.report_reject("policy", v.reject)
        assert r.guard.tripped
        vg = r.guard.approve_gripper(0.05, GripperState(0.0, 0.0, 0.05, 0.0, 0.0, False), 0.0)
        assert vg.reject is not None and vg.reject.startswith("guard tripped: ")
        await r.wd.wait_stopped()

    run(main())


# --------------------------------------------------------------------------- stopper failures, clear


def test_stopper_error_and_timeout_are_recorded() -> None:
    async def boom(level: Level, reason: str) -> None:
        raise RuntimeError("servo stop refused")

    async def hang(level: Level, reason: str) -> None:
        await asyncio.sleep(30)

    async def main() -> None:
        r = Rig(boom)
        r.wd.report_fault("arm", "timeout", "", Level.STOP)
        await r.wd.wait_stopped()
        assert r.wd.last_event is not None and "servo stop refused" in (r.wd.last_event.stop_error or "")
        r2 = Rig(hang)
        r2.wd._stopper_timeout = 0.05
        r2.wd.report_fault("arm", "timeout", "", Level.STOP)
        await asyncio.wait_for(r2.wd.wait_stopped(), 2.0)
        assert "did not finish" in (r2.wd.last_event.stop_error or "")  # type: ignore[union-attr]
        assert r2.wd.level == Level.STOP

    run(main())


def test_clear_requires_operator_and_finished_stop() -> None:
    async def slow(level: Level, reason: str) -> None:
        await asyncio.sleep(0.05)

    async def main() -> None:
        r = Rig(slow)
        r.wd.input_seen("camera.wrist", r.clock.t)
        r.wd.report_fault("arm", "protective_stop", "", Level.PROTECTIVE_STOP)
        await asyncio.sleep(0)
        assert r.wd.clear("alice") is False and r.wd.level == Level.PROTECTIVE_STOP  # still stopping
        await r.wd.wait_stopped()
        with pytest.raises(ValueError):
            r.wd.clear("")
        assert r.wd.level == Level.PROTECTIVE_STOP and r.guard.tripped
        assert r.wd.clear("alice") is True
        assert r.wd.level == Level.OK and not r.guard.tripped and r.arm_ok()
        assert await r.wd.tick() == Level.OK  # inputs get a fresh start after the clear

    run(main())


def test_events_are_logged(capsys: pytest.CaptureFixture[str]) -> None:
    from structlog.testing import capture_logs

    r = Rig()
    with capture_logs() as logs:
        r.wd.report_fault("arm", "protective_stop", "force", Level.PROTECTIVE_STOP)
        asyncio.run(r.wd.tick())
    ev = [e for e in logs if e["event"] == "watchdog.event"]
    assert ev and ev[0]["safety_level"] == "PROTECTIVE_STOP" and "force" in ev[0]["reason"]
    assert ev[0]["t_detect"] == r.clock.t
    assert any(e["event"] == "guard.trip" for e in logs)
