"""Non-inline (learned) policies in the service: the next chunk is computed while the current one
executes, late actions are dropped and counted, and the arm is never left without a due action.

Lockstep runs model an inference latency with ``policy.lockstep_latency_s`` (virtual time, so
the figures do not depend on this machine's speed); one real-time run checks the worker thread.
The policy is a LearnedPolicy around the real tiny ``Standin`` module."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.hil.harness import Run, make_config, run
from tests.hil.test_episode import REALTIME_HEADROOM
from tests.policy.test_learned_policy import Standin, settings
from vista_rt.policy.base import Policy
from vista_rt.policy.learned import LearnedPolicy
from vista_rt.policy.variants import get_variant
from vista_rt.safety.watchdog import Level

pytestmark = [pytest.mark.hil]

TICK = 0.05


def learned(variant: str = "vista", **kw: Any) -> Any:
    def wrap(_expert: Policy) -> Policy:
        # a slow drift along +x, the gripper closing 0.5 mm per action
        return LearnedPolicy(Standin(get_variant(variant), step=0.0005, grip=-0.0005, **kw), settings())

    return wrap


def lockstep(tmp_path: Path, **kw: Any) -> Run:
    cfg = make_config(tmp_path, task__time_limit_s=2.0, **kw)
    return run(cfg, learned())


def sent_rows(r: Run) -> Any:
    assert r.recording is not None
    return r.recording.episode(0).stream("action")


def test_chunks_arrive_before_the_current_one_runs_out(tmp_path: Path) -> None:
    r = lockstep(tmp_path, policy__lockstep_latency_s=0.12)
    res = r.result
    assert res.level == Level.OK, res.events
    # latency 0.12 s -> lead ceil(2.4) + 1 = 4 actions: every chunk lands with actions left
    assert res.starved_ticks == 0
    # each chunk arrives at the first tick >= 0.12 s after its observation, 3 ticks later: its
    # first 3 actions are past, dropped and counted (the last chunk may still be pending)
    assert res.inferences >= 5
    assert res.late_actions in (3 * res.inferences, 3 * (res.inferences - 1))
    act = sent_rows(r)
    first = int(np.argmax(act["sent_arm"]))
    assert np.all(act["sent_arm"][first:])  # from the first chunk on, the arm gets a target every tick
    # the targets follow the policy: the 0.5 mm/action drift along x accumulates
    x = act["tcp_target"][first:, 0]
    assert x[-1] - x[0] > 0.003


def test_a_lead_too_short_for_the_latency_starves_the_arm(tmp_path: Path) -> None:
    r = lockstep(tmp_path, policy__lockstep_latency_s=0.12, policy__replan_lead=1)
    assert r.result.starved_ticks > 0
    act = sent_rows(r)
    first = int(np.argmax(act["sent_arm"]))
    assert not np.all(act["sent_arm"][first:])


def test_without_latency_chunks_run_to_their_end_and_nothing_is_late(tmp_path: Path) -> None:
    r = lockstep(tmp_path)
    res = r.result
    assert res.late_actions == 0 and res.starved_ticks == 0
    # lead 1: a chunk of 8 is replaced when 1 action is left, so one inference per 7 ticks
    assert res.inferences == pytest.approx(res.ticks / 7, abs=2)


def test_lockstep_runs_are_deterministic(tmp_path: Path) -> None:
    a = sent_rows(lockstep(tmp_path / "a", policy__lockstep_latency_s=0.07))
    b = sent_rows(lockstep(tmp_path / "b", policy__lockstep_latency_s=0.07))
    n = min(len(a), len(b))
    assert n > 20
    assert np.array_equal(a["tcp_target"][:n], b["tcp_target"][:n], equal_nan=True)
    assert np.array_equal(a["gripper_target"][:n], b["gripper_target"][:n], equal_nan=True)


def test_absolute_gripper_targets_reach_the_gripper(tmp_path: Path) -> None:
    cfg = make_config(tmp_path, task__time_limit_s=1.5)
    r = run(cfg, learned("vista-abs"))  # targets 0.5 mm below the measured width
    act = sent_rows(r)
    sent = act["sent_gripper"].astype(bool)
    assert sent.sum() > 5
    # the width sent is the target (newest width at inference - 0.5 mm), within the guard's clamps
    inc = act["gripper_delta"][sent]
    assert np.all(inc < 0) and np.all(inc > -0.0045)


@pytest.mark.slow
def test_realtime_inference_runs_off_the_event_loop(tmp_path: Path) -> None:
    # a 60 ms inference (longer than a tick) with a 5-action lead: each chunk arrives at least a
    # tick after its observation, so its first action is dropped as late, while the command task
    # keeps ticking from the current chunk (bounds loose: a loaded 2-core machine skips ticks)
    cfg = make_config(tmp_path, task__time_limit_s=2.0, policy__replan_lead=5, **REALTIME_HEADROOM)
    r = run(cfg, learned(delay_s=0.06))
    res = r.result
    assert res.inferences >= 3
    assert res.late_actions >= res.inferences - 1
    act = sent_rows(r)
    assert len(act) >= 2 * res.inferences  # command ticks went on between (and during) inferences


def test_a_hung_inference_in_lockstep_stops_the_arm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import vista_rt.runtime.service as service

    monkeypatch.setattr(service, "LOCKSTEP_INFERENCE_TIMEOUT_S", 0.3)
    r = run(make_config(tmp_path, task__time_limit_s=2.0), learned(delay_s=1.0))
    assert r.result.level == Level.STOP
    ev = r.first_event(Level.STOP)
    assert ev.source == "policy" and "did not return within" in ev.reason, ev


@pytest.mark.slow
def test_a_hung_inference_in_realtime_stops_the_arm_once_the_chunk_runs_out(tmp_path: Path) -> None:
    # budgets enforced, the other stages' as loose as a tick allows and ten overruns in a row
    # before a stop: a slow CI minute (camera stage 45-60 ms for a dozen ticks) must not trip
    # them first, while the starved policy stage overruns every tick once the chunk runs out
    relaxed = {
        **REALTIME_HEADROOM,
        "runtime__watchdog__enforce_budgets": "always",
        "runtime__watchdog__overruns_before_stop": 10,
    }
    relaxed |= {f"runtime__budgets__{s}": 0.049 for s in ("camera", "perception", "command")}
    r = run(make_config(tmp_path, task__time_limit_s=3.0, **relaxed), learned(delay_s=2.5))
    assert r.result.level == Level.STOP
    ev = r.first_event(Level.STOP)
    assert ev.source == "policy" and "stage policy took" in ev.reason, ev
    assert r.result.inferences == 1
