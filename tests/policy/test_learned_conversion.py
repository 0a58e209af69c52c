"""The runtime's observation conversion equals ``vista-rt record``'s on the same frames: a short
recorded expert episode is converted by record.episode_arrays, and the same recorded frames and
states are fed to LearnedPolicy tick by tick; clouds (global and wrist) and states must match."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import numpy as np
import pytest

from hw.types import GripperState, RGBDFrame
from tests.policy.test_learned_policy import Standin, arm_state, settings
from vista_rt.app import run_episodes
from vista_rt.config import Config
from vista_rt.perception.base import PerceptionOutput, TrackerStatus
from vista_rt.policy.base import CameraView, Observation
from vista_rt.policy.learned import LearnedPolicy
from vista_rt.policy.variants import get_variant
from vista_rt.record import camera_geometry, convert_options, episode_arrays, geometry_from_attrs
from vista_rt.recording import open_recording

os.environ.setdefault("MUJOCO_GL", "egl")

pytestmark = pytest.mark.hil


def test_runtime_conversion_equals_the_recorded_dataset(tmp_path: Path) -> None:
    cfg = Config.model_validate(
        {"recorder": {"out_dir": str(tmp_path)}, "task": {"time_limit_s": 1.2}, "policy": {"name": "expert"}, "seed": 3}
    )
    summary = asyncio.run(run_episodes(cfg))
    assert summary.recording is not None
    res = summary.results[0]
    rec = open_recording(summary.recording)
    ep = rec.episode(0)
    geo = geometry_from_attrs(rec.attrs) or camera_geometry(cfg)
    opts = convert_options(cfg, points=128, wrist_points=64)
    rows = episode_arrays(ep, geo, opts, seed=res.seed)
    n = rows["state"].shape[0]
    assert n > 10

    arm, grip = ep.stream("arm"), ep.stream("gripper")
    cams = {role: ep.stream(f"camera/{role}") for role in ("global", "wrist")}
    # the data's first state is on the rotation-vector branch of the first command target
    policy = LearnedPolicy(
        Standin(get_variant("dp3-wrist")), settings(convert=opts, rot_ref=tuple(rows["action"][0, 3:6]))
    )
    policy.reset(res.seed)
    checked = 0
    for r, t in enumerate(rows["timestamp"]):
        ia = int(np.searchsorted(arm.t, t, side="right")) - 1
        ig = int(np.searchsorted(grip.t, t, side="right")) - 1
        views = {}
        for role, s in cams.items():
            i = int(np.searchsorted(s.t, t, side="right")) - 1
            g = geo[role]
            frame = RGBDFrame(
                int(s["seq"][i]), float(s.t[i]), float(s["t_device"][i]), s["color"][i], s["depth"][i], role
            )
            views[role] = CameraView(frame, g.K, g.T_parent_cam, g.parent)
        gs = GripperState(float(grip.t[ig]), float(grip.t[ig]), float(grip["width"][ig]), 0.0, 0.0, False)
        per = PerceptionOutput(float(t), r, np.zeros((16, 4), np.float32), 0.0, 0.0, 0.0, TrackerStatus.ORACLE, True)
        obs = Observation(
            t=float(t), arm=[arm_state(float(arm.t[ia]), arm["tcp_pose"][ia])], gripper=[gs], perception=[per],
            vdf_window=np.zeros((4, 16, 4), np.float32), c_window=np.zeros(4, np.float32), cameras=views,
        )  # fmt: skip
        x = policy.tensors(obs)
        assert np.array_equal(x["point_cloud"][0, -1].numpy(), rows["point_cloud"][r]), f"row {r}"
        assert np.array_equal(x["wrist_point_cloud"][0, -1].numpy(), rows["wrist_point_cloud"][r]), f"row {r}"
        assert np.allclose(x["state"][0, -1].numpy(), rows["state"][r], atol=1e-6), f"row {r}"
        if r:
            assert np.allclose(x["state"][0, 0].numpy(), rows["state"][r - 1], atol=1e-6)
        checked += 1
    assert checked == n
    assert np.abs(rows["point_cloud"][:, :, :3]).sum() > 0  # real clouds, not empty-crop zeros
