"""Fault injection on the simulated HAL: each fault reaches the expected escalation within a
stated bound, the stop command goes out within one tick of detection, no command leaves the
safety guard after the trip, and the recording holds everything up to the trip.

Bounds (episode time; tick = 50 ms, staleness limits and device timeout from config.yaml).
In lockstep, virtual time stands still while a call hangs (the wall-clock timeout is long, so
that results never depend on machine load), so a hang is detected within one tick of
episode time; in real time the bound adds ``device_timeout_s``.

| fault                   | level           | detected within (from injection)               |
|-------------------------|-----------------|-----------------------------------------------|
| camera stops            | STOP            | stale_factor_stop * staleness.camera + 1 tick |
| camera frames freeze    | STOP            | stale_factor_stop * staleness.camera + 1 tick |
| arm disconnects         | PROTECTIVE_STOP | 1 tick                                        |
| arm protective stop     | PROTECTIVE_STOP | 1 tick                                        |
| gripper times out       | STOP            | device_timeout_s + 1 tick (lockstep: 1 tick)  |
| policy returns NaN      | STOP            | rejects_before_stop ticks                     |
| stage exceeds budget    | STOP            | overruns_before_stop ticks                    |
| device call hangs       | STOP            | device_timeout_s + 1 tick (lockstep: 1 tick)  |
| physics blow-up (sim)   | PROTECTIVE_STOP | 1 tick; the episode is reported invalid       |
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.hil.harness import FaultyPolicy, Run, make_config, run
from vista_rt.config import Config
from vista_rt.evaluation import EpisodeRow
from vista_rt.safety.watchdog import Level

pytestmark = [pytest.mark.hil, pytest.mark.slow]

TICK = 0.05
AT = 3.0  # s after reset: the gripper is closing on the object


def check_trip(r: Run, cfg: Config, level: Level, bound: float, source: str | None = None) -> None:
    res = r.result
    assert res.level == level, (res.level, res.events)
    ev = r.first_event(Level.STOP)
    assert ev.level == level, ev
    if source is not None:
        assert ev.source.startswith(source), ev
    # detection bound, measured from the injection time (episodes start at t = 0 after reset)
    t0 = _episode_start(r)
    assert ev.t_detect - (t0 + AT) <= bound + 1e-6, (ev, t0)
    # the stop command went out within one tick of the detection
    assert ev.t_action is not None and ev.t_action - ev.t_detect <= TICK + 1e-6, ev
    assert ev.stop_error is None
    # no command left the guard after the trip
    assert r.recording is not None
    ep = r.recording.episode(0)
    act = ep.stream("action")
    sent = act["sent_arm"] | act["sent_gripper"]
    after = act.t > ev.t_detect + 1e-9
    assert not np.any(sent & after), act.t[sent & after]
    # the recording holds everything up to the trip
    arm = ep.stream("arm")
    assert arm.t[0] <= t0 + TICK and arm.t[-1] >= ev.t_detect - TICK
    events = ep.safety_events
    assert any(e["reason"] == ev.reason for e in events), events


def _episode_start(r: Run) -> float:
    assert r.recording is not None
    return float(r.recording.episode(0).stream("arm").t[0])


def fault_cfg(tmp_path: Path, kind: str, target: str = "", **kw: Any) -> Config:
    return make_config(tmp_path, hal__sim__faults=[{"kind": kind, "target": target, "at_s": AT}], **kw)


def stale_bound(cfg: Config) -> float:
    return cfg.runtime.watchdog.stale_factor_stop * cfg.runtime.staleness.camera + TICK


def test_camera_stops_delivering(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "camera_stop", "wrist")
    r = run(cfg)
    check_trip(r, cfg, Level.STOP, stale_bound(cfg), "camera.wrist")
    holds = [e for e in r.result.events if e.level == Level.HOLD and e.source.startswith("camera.wrist")]
    assert holds and holds[0].t_detect < r.first_event(Level.STOP).t_detect  # hold came first


def test_camera_frames_freeze(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "camera_freeze", "global")
    r = run(cfg)
    check_trip(r, cfg, Level.STOP, stale_bound(cfg), "camera.global")


def test_arm_disconnects(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "arm_disconnect")
    r = run(cfg)
    check_trip(r, cfg, Level.PROTECTIVE_STOP, TICK, "arm")


def test_arm_protective_stop(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "arm_protective_stop")
    r = run(cfg)
    check_trip(r, cfg, Level.PROTECTIVE_STOP, TICK, "arm")


def test_physics_blowup_latches_a_protective_stop_and_marks_the_episode_invalid(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "physics_blowup")
    r = run(cfg)
    check_trip(r, cfg, Level.PROTECTIVE_STOP, TICK, "arm")
    res = r.result
    assert not res.success
    assert res.reason.startswith("invalid: simulation diverged at t="), res.reason
    assert "bad qvel" in res.reason
    t_div = float(res.info["sim_diverged"])
    t0 = _episode_start(r)
    assert t0 + AT - 1e-6 <= t_div <= t0 + AT + 0.01, (t_div, t0)
    # sim time stayed continuous through MuJoCo's reset: the arm stream never runs backwards
    assert r.recording is not None
    t_arm = r.recording.episode(0).stream("arm").t
    assert np.all(np.diff(t_arm) > 0)
    row = EpisodeRow.from_result(res)
    assert row.invalid and row.outcome == "invalid (simulation diverged)"


def test_gripper_times_out(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "gripper_timeout")
    r = run(cfg)
    check_trip(r, cfg, Level.STOP, TICK, "gripper")


def test_device_call_hangs(tmp_path: Path) -> None:
    cfg = fault_cfg(tmp_path, "device_hang", "gripper")
    r = run(cfg)
    check_trip(r, cfg, Level.STOP, TICK, "gripper")


def test_policy_returns_nan(tmp_path: Path) -> None:
    cfg = make_config(tmp_path)
    r = run(cfg, lambda inner: FaultyPolicy(inner, AT, "nan"))
    n = cfg.runtime.watchdog.rejects_before_stop
    check_trip(r, cfg, Level.STOP, n * TICK, "policy")
    assert "finite" in r.first_event(Level.HOLD).reason or "nan" in r.first_event(Level.HOLD).reason.lower()


def test_stage_exceeds_its_budget(tmp_path: Path) -> None:
    # only the policy may overrun: the other stages get the whole tick (a loaded CI machine
    # must not make them the first to overrun)
    cfg = make_config(
        tmp_path,
        runtime__watchdog__enforce_budgets="always",
        runtime__budgets__camera=0.045,
        runtime__budgets__perception=0.045,
        runtime__budgets__command=0.045,
        policy__replan_lead=8,  # a fresh chunk every tick, so every tick's inference overruns
    )
    slow = cfg.runtime.budgets.policy * 1.6
    r = run(cfg, lambda inner: FaultyPolicy(inner, AT, "slow", sleep_s=slow))
    n = cfg.runtime.watchdog.overruns_before_stop
    check_trip(r, cfg, Level.STOP, n * TICK, "policy")
