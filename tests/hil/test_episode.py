"""Hardware-in-the-loop: full episodes of the service against the simulated HAL."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.hil.harness import make_config, run
from vista_rt.safety.watchdog import Level

pytestmark = [pytest.mark.hil, pytest.mark.slow]

# Real-time runs on a shared 2-core CI machine: this checks that the same code runs on the wall
# clock, not how fast the machine is, so limits that a busy CPU could trip get headroom
# (tools/bench_runtime.py measures lateness; tests/hil/test_faults.py checks the escalations).
REALTIME_HEADROOM = {
    "runtime__time_mode": "realtime",
    "runtime__watchdog__enforce_budgets": "never",
    "runtime__watchdog__arm_watchdog_hz": 2.0,
    "runtime__staleness__camera": 0.5,
    "runtime__staleness__arm_state": 1.0,
    "runtime__staleness__gripper_state": 1.0,
    "runtime__staleness__perception": 1.0,
}


def test_lockstep_grasp_episode_succeeds_and_is_recorded(tmp_path: Path) -> None:
    r = run(make_config(tmp_path))
    res = r.result
    assert res.success, res.reason
    assert res.level == Level.OK
    assert res.metrics["lift_m"] > 0.04
    assert res.late_actions == 0
    # the recording holds the whole episode: state, perception, actions, both cameras
    assert r.recording is not None
    ep = r.recording.episode(0)
    arm = ep.stream("arm")
    assert len(arm) >= res.ticks - 1
    assert arm.t[-1] == pytest.approx(res.sim_time_s, abs=0.1)
    per = ep.stream("perception")
    c = per["c_t"]
    assert c.max() > 0.5 and c[:5].max() < 0.1  # contact appears only once the fingers close
    assert ep.stream("camera/wrist")["color"].shape[1:] == (240, 424, 3)
    assert ep.result is not None and ep.result["success"] is True
    # lockstep runs are deterministic: the same seed gives the same trajectory
    r2 = run(make_config(tmp_path / "again"))
    arm2 = r2.recording.episode(0).stream("arm") if r2.recording else None
    assert arm2 is not None
    n = min(len(arm), len(arm2))
    assert np.allclose(arm["tcp_pose"][:n], arm2["tcp_pose"][:n])


def test_realtime_mode_runs_the_same_code(tmp_path: Path) -> None:
    # budgets are enforced in real time, but whether a loaded CI machine meets them is not what
    # this test is about (tools/bench_runtime.py measures that): count overruns, don't escalate
    cfg = make_config(tmp_path, task__time_limit_s=2.0, **REALTIME_HEADROOM)
    r = run(cfg)
    res = r.result
    # two seconds of wall time: the controller is still approaching; nothing tripped
    assert res.level <= Level.HOLD, res.events
    assert 1.8 <= res.sim_time_s <= 2.6
    assert res.ticks >= 30


def test_vision_perception_is_the_default_and_the_expert_grasps_with_it(tmp_path: Path) -> None:
    from vista_rt.perception.engine import VisionPerception

    cfg = make_config(tmp_path, perception__mode="auto", recorder__enabled=False)
    seen: list[object] = []
    import vista_rt.app as app

    original = app.make_perception

    def recording_make(c: object, hal: object) -> object:
        p = original(c, hal)  # type: ignore[arg-type]
        seen.append(p)
        return p

    app.make_perception = recording_make  # type: ignore[assignment]
    try:
        res = run(cfg).result
    finally:
        app.make_perception = original
    assert seen and isinstance(seen[0], VisionPerception)  # a wrist camera is configured: vision
    assert res.success, res.reason
    assert res.metrics["lift_m"] > 0.04


def test_an_episode_depends_on_its_seed_alone_not_on_the_episodes_before_it(tmp_path: Path) -> None:
    # every simulated episode runs in a new world (physics at time 0, devices built from its
    # seed): the second episode of a run from seed 7000 replays exactly as seed 7001 run alone
    quiet = {"recorder__cameras": []}
    pair = run(make_config(tmp_path / "pair", seed=7000, episodes=2, **quiet))
    alone = run(make_config(tmp_path / "alone", seed=7001, episodes=1, **quiet))
    second, only = pair.summary.results[1], alone.summary.results[0]
    assert (second.seed, only.seed) == (7001, 7001)
    assert second.metrics == only.metrics
    assert second.sim_time_s == only.sim_time_s
    assert pair.recording is not None and alone.recording is not None
    a, b = pair.recording.episode(1).stream("arm"), alone.recording.episode(0).stream("arm")
    assert a.t[0] == b.t[0] < 0.1  # the second episode's clock starts again with its world
    assert np.array_equal(a["tcp_pose"], b["tcp_pose"])
    assert np.array_equal(a.t, b.t)
