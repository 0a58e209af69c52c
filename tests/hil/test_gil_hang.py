"""A device call that hangs holding the GIL cannot stall the watchdog."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import vista_rt.app as app
from tests.hil.gil_camera import GilHangingCamera
from tests.hil.harness import make_config, run
from tests.hil.test_episode import REALTIME_HEADROOM
from vista_rt.safety.watchdog import Level

pytestmark = [pytest.mark.hil, pytest.mark.slow]


def test_gil_holding_hang_in_a_device_process_is_a_timeout(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    original = app.build_hal
    hosts: list[GilHangingCamera] = []

    def build_with_hanging_wrist(ctx: Any) -> Any:
        hal = original(ctx)
        cam = GilHangingCamera("wrist", hal.cameras["wrist"], hang_after=40, clock=ctx.clock)
        hosts.append(cam)
        hal.cameras["wrist"] = cam
        return hal

    monkeypatch.setattr(app, "build_hal", build_with_hanging_wrist)
    cfg = make_config(tmp_path, task__time_limit_s=6.0, **REALTIME_HEADROOM)
    r = run(cfg)
    res = r.result
    assert res.level == Level.STOP, res.events
    ev = r.first_event(Level.STOP)
    assert ev.source == "camera.wrist", ev
    assert ev.t_action is not None and ev.t_action - ev.t_detect <= 0.05
    # the hang began after 40 frames (~2 s); the stop came within the staleness bound
    limit = cfg.runtime.watchdog.stale_factor_stop * cfg.runtime.staleness.camera
    assert r.recording is not None
    wrist = r.recording.episode(0).stream("camera/wrist")
    last_frame = float(wrist.t[-1])
    assert ev.t_detect - last_frame <= limit + 0.1, (ev.t_detect, last_frame)
    # while the driver process was stuck holding its GIL, the service's loop kept ticking
    lateness = r.summary.stats.stage("lateness.watchdog").samples()
    assert lateness.size > 40 and float(np.max(lateness)) < 0.5, np.max(lateness)  # in-process: frozen for 3600 s
    assert hosts[0].host.hung
