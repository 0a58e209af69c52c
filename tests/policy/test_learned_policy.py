"""LearnedPolicy: observation tensors, history, chunk slicing and timestamps, gripper action
spaces, seeding. ``Standin`` is a real (tiny) torch module following the model API, so that the
runtime side is tested on behaviour it can predict; the real PolicyModel is covered too."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from hw.types import ArmState, GripperState, RGBDFrame, RobotMode, SafetyMode
from vista_rt.config import Config
from vista_rt.perception.base import PerceptionOutput, TrackerStatus
from vista_rt.policy.base import CameraView, Observation
from vista_rt.policy.learned import LearnedPolicy, LearnedSettings
from vista_rt.policy.obs import CloudConverter, cloud_seed
from vista_rt.policy.variants import VariantSpec, get_variant
from vista_rt.record import ConvertOptions, convert_options

PERIOD = 0.05
HOME = np.array([0.0, -0.3, 0.2, np.pi, 0.0, 0.0])


class Standin(nn.Module):
    """Follows the PolicyModel API: ``spec``, ``horizon``, ``n_obs_steps``, ``predict_action``.

    Action ``k`` of the horizon is the newest state's pose moved ``step`` metres along x per index
    (so an action tells which index it is), plus Gaussian noise of ``noise`` m drawn from the
    generator; the gripper column is ``grip`` (relative: an increment; absolute: newest width +
    ``grip``). ``delay_s`` sleeps in each call (an inference of that duration, GIL released)."""

    def __init__(
        self,
        spec: VariantSpec,
        horizon: int = 16,
        n_obs_steps: int = 2,
        step: float = 0.001,
        grip: float = -0.001,
        noise: float = 1e-5,
        delay_s: float = 0.0,
    ) -> None:
        super().__init__()
        self.spec = spec
        self._horizon = horizon
        self._n_obs_steps = n_obs_steps
        self.register_buffer("offsets", torch.arange(horizon, dtype=torch.float32) * step)
        self.grip = grip
        self.noise = noise
        self.delay_s = delay_s
        self.seen: list[dict[str, Tensor]] = []

    @property
    def horizon(self) -> int:
        return self._horizon

    @property
    def n_obs_steps(self) -> int:
        return self._n_obs_steps

    @torch.no_grad()
    def predict_action(self, obs: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        self.seen.append(obs)
        if self.delay_s:
            time.sleep(self.delay_s)
        state = obs["state"][:, -1]  # (B, 7)
        b = state.shape[0]
        out = state[:, None, :].repeat(1, self.horizon, 1).clone()
        out[..., 0] += self.offsets
        if self.spec.gripper_action == "relative":
            out[..., 6] = self.grip
        else:
            out[..., 6] = state[:, None, 6] + self.grip
        out[..., :6] += torch.randn((b, self.horizon, 6), generator=generator) * self.noise
        return out


def settings(**kw: object) -> LearnedSettings:
    base = LearnedSettings(
        convert=convert_options(Config(), points=64, wrist_points=32),
        n_obs_steps=2,
        n_action_steps=8,
        horizon=16,
        vdf_horizon=4,
        vdf_points=16,
        period=PERIOD,
    )
    return replace(base, **kw)  # type: ignore[arg-type]


def global_view(seq: int, z_table: float = 0.05, seed: int = 0) -> CameraView:
    """A 64x48 camera 0.5 m above the table looking straight down, seeing a plane at ``z_table``."""
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, -0.3, 0.5]
    rng = np.random.default_rng(seed + seq)
    depth = np.full((48, 64), 0.5 - z_table, dtype=np.float32) + rng.uniform(-0.002, 0.002, (48, 64)).astype(np.float32)
    depth[:4] = 0.0  # invalid rows
    color = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return CameraView(RGBDFrame(seq, 0.05 * seq, 0.05 * seq, color, depth, "test"), K, T, "base")


def arm_state(t: float, pose: np.ndarray) -> ArmState:
    return ArmState(
        t_controller=t,
        t_host=t,
        tcp_pose=np.asarray(pose, dtype=np.float64),
        joints=np.zeros(6),
        tcp_speed=np.zeros(6),
        tcp_force=np.zeros(6),
        safety_mode=SafetyMode.NORMAL,
        robot_mode=RobotMode.RUNNING,
        program_running=True,
        connected=True,
    )


def observation(tick: int, pose: np.ndarray = HOME, width: float = 0.05, views: dict[str, CameraView] | None = None,
                horizon: int = 4, n: int = 16) -> Observation:  # fmt: skip
    t = tick * PERIOD
    grip = GripperState(t_host=t, t_device=t, width=width, speed=0.0, force=0.0, moving=False)
    per = PerceptionOutput(
        t_capture=t, seq=tick, vdf=np.zeros((n, 4), np.float32), energy=0.0, c_raw=0.0, c_t=0.2,
        status=TrackerStatus.TRACK, valid=True,
    )  # fmt: skip
    vdf = np.full((horizon, n, 4), 0.001 * tick, dtype=np.float32)
    c = np.linspace(0.0, 1.0, horizon).astype(np.float32)
    return Observation(
        t=t, arm=[arm_state(t, pose)], gripper=[grip], perception=[per], vdf_window=vdf, c_window=c,
        cameras=views if views is not None else {"global": global_view(tick)},
    )  # fmt: skip


def test_chunk_is_the_executed_slice_stamped_with_the_observation_time() -> None:
    model = Standin(get_variant("vista"), step=0.001, noise=0.0)
    p = LearnedPolicy(model, settings())
    p.reset(0)
    obs = observation(7)
    chunk = p.predict(obs)
    assert chunk.t0 == obs.t and chunk.dt == PERIOD and len(chunk) == 8
    # arm: a dataset row's target is due one tick after the row, so the pose due at the
    # observation's tick + i is horizon index i (rows n_obs_steps - 2 = 0 .. 7): 0 .. 7 mm
    assert np.allclose(chunk.arm_poses[:, 0] - HOME[0], 0.001 * np.arange(0, 8), atol=1e-6)
    assert np.allclose(chunk.times(), obs.t + PERIOD * np.arange(8))
    assert chunk.gripper_targets is None and np.allclose(chunk.gripper_deltas, -0.001)
    assert chunk.index_at(obs.t) == 0  # the first action is the one for the observation's tick
    # the gripper increments are horizon indices 1..8, applied at their own ticks (constant here)


def test_absolute_variant_returns_width_targets() -> None:
    p = LearnedPolicy(Standin(get_variant("vista-abs"), grip=-0.003, noise=0.0), settings())
    p.reset(0)
    chunk = p.predict(observation(3, width=0.04))
    assert chunk.gripper_targets is not None
    assert np.allclose(chunk.gripper_targets, 0.037) and np.all(chunk.gripper_deltas == 0)


def test_n_action_steps_must_fit_the_horizon() -> None:
    with pytest.raises(ValueError, match="exceeds the model's horizon 16"):
        settings(n_action_steps=16)


def test_tensors_have_the_interface_shapes_and_a_per_tick_history() -> None:
    model = Standin(get_variant("vista"))
    p = LearnedPolicy(model, settings())
    p.reset(1)
    # the first observation: the history is padded by repeating it
    x = p.tensors(observation(0, width=0.05))
    assert x["point_cloud"].shape == (1, 2, 64, 6) and x["state"].shape == (1, 2, 7)
    assert x["vdf"].shape == (1, 4, 16, 4) and x["c_t"].shape == (1, 4)
    assert "wrist_point_cloud" not in x and "tactile" not in x
    assert torch.equal(x["point_cloud"][0, 0], x["point_cloud"][0, 1])
    # ticks observed without a prediction still count: the window is (tick 1, tick 2)
    p.observe(observation(1, width=0.049))
    x = p.tensors(observation(2, width=0.048))
    assert np.allclose(x["state"][0, :, 6].numpy(), [0.049, 0.048])
    assert not torch.equal(x["point_cloud"][0, 0], x["point_cloud"][0, 1])
    assert x["point_cloud"].dtype == torch.float32 and float(x["c_t"][0, -1]) == 1.0
    # the cloud of the newest frame is the record conversion with the record seed (frame 2)
    conv = CloudConverter("global", p.settings.convert)
    expect = conv.cloud(global_view(2), cloud_seed(1, "global", 2))
    assert np.array_equal(x["point_cloud"][0, 1].numpy(), expect)
    z = x["point_cloud"][0, 1, :, 2].numpy()
    assert np.all(np.abs(z - 0.05) < 0.003)  # the table plane, in the base frame


def test_rotation_vector_stays_on_one_branch_across_the_half_turn() -> None:
    p = LearnedPolicy(Standin(get_variant("dp3")), settings(rot_ref=(np.pi, 0.0, 0.0)))
    p.reset(0)
    a = HOME.copy()
    a[3:] = [-np.pi + 0.01, 0.0, 0.0]  # the same tool-down rotation reported on the other branch
    p.observe(observation(0, pose=a))
    b = HOME.copy()
    b[3:] = [np.pi - 0.01, 0.0, 0.0]
    x = p.tensors(observation(1, pose=b))
    rx = x["state"][0, :, 3].numpy()
    assert np.allclose(rx, [np.pi + 0.01, np.pi - 0.01], atol=1e-5)


def test_vdf_window_must_match_the_checkpoint() -> None:
    p = LearnedPolicy(Standin(get_variant("vista")), settings())
    p.reset(0)
    with pytest.raises(ValueError, match=r"perception\.horizon and perception\.n_points must match"):
        p.tensors(observation(0, horizon=3))
    # a variant without the VDF branch does not read it
    q = LearnedPolicy(Standin(get_variant("dp3")), settings())
    q.reset(0)
    assert "vdf" not in q.tensors(observation(0, horizon=3))


def test_wrist_variant_needs_the_wrist_camera() -> None:
    p = LearnedPolicy(Standin(get_variant("dp3-wrist")), settings())
    p.reset(0)
    with pytest.raises(ValueError, match="needs the 'wrist' camera"):
        p.predict(observation(0))


def test_reset_seeds_the_sampler() -> None:
    model = Standin(get_variant("vista"), noise=0.01)
    p = LearnedPolicy(model, settings())

    def run(seed: int) -> np.ndarray:
        p.reset(seed)
        return np.concatenate([p.predict(observation(k)).arm_poses for k in range(3)])

    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_real_policy_model_runs_through_the_policy() -> None:
    from tests.learning.synth import TINY_MODEL
    from vista_rt.policy.model import ModelConfig, PolicyModel

    torch.manual_seed(0)
    cfg = replace(ModelConfig(cloud_points=64, cloud_channels=6, vdf_points=16), **TINY_MODEL)
    model = PolicyModel(get_variant("vista"), cfg).eval()
    p = LearnedPolicy(model, settings(convert=ConvertOptions(points=64, wrist_points=32)))
    p.reset(0)
    first = p.predict(observation(0))
    p.reset(0)
    again = p.predict(observation(0))
    assert len(first) == 8 and np.all(np.isfinite(first.arm_poses))
    assert np.array_equal(first.arm_poses, again.arm_poses)  # deterministic under a seed
    assert p.timing.model_s > 0 and p.timing.convert_s > 0
