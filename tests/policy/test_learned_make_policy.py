"""app.make_policy for learned policies: checkpoints from policy.checkpoint, the task's shipped
one, ``auto``, and one-line refusals of checkpoints that do not fit (exit 2 from ``run``)."""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from hw.interfaces import Hal
from hw.registry import BuildContext, build_hal
from tests.learning.synth import TINY_MODEL
from vista_rt import app
from vista_rt.config import Config
from vista_rt.console import Console
from vista_rt.learning.checkpoint import CheckpointMeta, save_checkpoint
from vista_rt.learning.normaliser import FieldStats
from vista_rt.policy import learned
from vista_rt.policy.learned import LearnedPolicy
from vista_rt.policy.model import ModelConfig, PolicyModel, example_obs
from vista_rt.policy.variants import get_variant
from vista_rt.runtime.clock import LockstepClock
from vista_rt.tasks.base import get_task

HOME = (0.0, -0.30, 0.25, np.pi, 0.0, 0.0)


def stats(center: Any, half: Any) -> FieldStats:
    c = np.asarray(center, dtype=np.float64)
    h = np.broadcast_to(np.asarray(half, dtype=np.float64), c.shape).copy()
    return FieldStats(c, h, c - h, c + h)


def write_checkpoint(stem: Path, variant: str = "vista", task: str = "grasping", **model: Any) -> Path:
    """A small random-init PolicyModel whose normaliser keeps its actions within a few mm of the
    home pose (clip_sample clips to the training range), saved through the checkpoint module."""
    torch.manual_seed(0)
    spec = get_variant(variant)
    mc = replace(ModelConfig(cloud_points=64, wrist_points=32, vdf_points=16, vdf_horizon=4), **TINY_MODEL, **model)
    m = PolicyModel(spec, mc).eval()
    grip = 0.05 if spec.gripper_action == "absolute" else 0.0
    fields = {
        "action": stats([*HOME, grip], [0.002, 0.002, 0.002, 0.01, 0.01, 0.01, 0.001]),
        "state": stats([*HOME, 0.05], [0.05, 0.05, 0.05, 0.1, 0.1, 0.1, 0.04]),
        "point_cloud": stats([0.0, -0.3, 0.1], [0.3, 0.25, 0.2]),
        "wrist_point_cloud": stats([0.0, 0.05, 0.0], [0.06, 0.06, 0.04]),
        "vdf": stats([0.0] * 4, [0.003] * 4),
    }
    m.normaliser.set_stats({k: v for k, v in fields.items() if k in m.normaliser.fields})
    meta = CheckpointMeta(
        variant=variant,
        task=task,
        model=mc,
        normaliser={k: v.to_json() for k, v in fields.items() if k in m.normaliser.fields},
        convert={"points": 64, "wrist_points": 32, "color": True},
    )
    return save_checkpoint(stem, m, meta)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "grasping-vista")


@pytest.fixture(scope="module")
def hal() -> Iterator[Hal]:
    cfg = Config()
    ctx = BuildContext(config=cfg.hal, clock=LockstepClock(), lockstep=True, seed=0)
    ctx.shared["sim_elements"] = get_task("grasping").scene_elements(cfg)
    h = build_hal(ctx)
    yield h
    world = h.extras.get("sim_world")
    close = getattr(world, "close", None)
    if callable(close):
        close()


def cfg_with(**policy: Any) -> Config:
    return Config.model_validate({"policy": policy, "recorder": {"enabled": False}})


def test_variant_from_a_checkpoint(ckpt: Path, hal: Hal) -> None:
    p = app.make_policy(cfg_with(name="vista", checkpoint=str(ckpt)), hal, get_task("grasping"))
    assert isinstance(p, LearnedPolicy) and not p.inline and p.name == "vista"
    s = p.settings
    assert (s.convert.points, s.n_obs_steps, s.n_action_steps, s.period) == (64, 2, 8, 0.05)
    assert s.rot_ref == pytest.approx((np.pi, 0.0, 0.0), abs=1e-6)  # the state normaliser's centre
    assert torch.get_num_threads() == 2
    # a checkpoint path as the policy name: the checkpoint names its variant
    q = app.make_policy(cfg_with(name=str(ckpt)), hal, get_task("grasping"))
    assert isinstance(q, LearnedPolicy) and q.name == "vista"


def test_mismatching_checkpoints_are_refused_with_one_line(ckpt: Path, tmp_path: Path, hal: Hal) -> None:
    task = get_task("grasping")
    cases = {
        "variant vista, not dp3": cfg_with(name="dp3", checkpoint=str(ckpt)),
        r"n_obs_steps 2, the config has policy\.n_obs_steps 3": cfg_with(
            name="vista", checkpoint=str(ckpt), n_obs_steps=3
        ),
        "holds 15 actions per chunk": cfg_with(name="vista", checkpoint=str(ckpt), n_action_steps=16),
    }
    for needle, cfg in cases.items():
        with pytest.raises(app.SetupError, match=needle) as exc:
            app.make_policy(cfg, hal, task)
        assert "\n" not in str(exc.value) and str(ckpt) in str(exc.value)
    points = Config.model_validate(
        {"policy": {"name": "vista", "checkpoint": str(ckpt)}, "perception": {"n_points": 8}}
    )
    with pytest.raises(app.SetupError, match=r"16 VDF points, the config has perception\.n_points 8"):
        app.make_policy(points, hal, task)
    other = write_checkpoint(tmp_path / "cap", task="cap-unscrewing")
    with pytest.raises(app.SetupError, match="task cap-unscrewing, the config runs grasping"):
        app.make_policy(cfg_with(name="vista", checkpoint=str(other)), hal, task)
    with pytest.raises(app.SetupError, match="checkpoint metadata not found"):
        app.make_policy(cfg_with(name="vista", checkpoint=str(tmp_path / "nothing.json")), hal, task)
    broken = tmp_path / "broken"
    write_checkpoint(broken)
    Path(str(broken) + ".safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(app.SetupError, match="corrupt weights file"):
        app.make_policy(cfg_with(name="vista", checkpoint=str(broken) + ".json"), hal, task)


def test_inference_steps_and_compile_from_the_config(ckpt: Path, hal: Hal) -> None:
    task = get_task("grasping")
    p = app.make_policy(cfg_with(name="vista", checkpoint=str(ckpt), inference_steps=2), hal, task)
    assert isinstance(p, LearnedPolicy)
    model = p.model
    assert isinstance(model, PolicyModel) and model.config.num_inference_steps == 2 and not model.compile_inference
    too_many = r"policy\.inference_steps = 101: the model has 100 diffusion timesteps, steps must be 1\.\.100"
    with pytest.raises(app.SetupError, match=too_many):
        app.make_policy(cfg_with(name="vista", checkpoint=str(ckpt), inference_steps=101), hal, task)
    # compiled and warmed up at load: the first chunk does not wait for the compiler
    q = app.make_policy(cfg_with(name="vista", checkpoint=str(ckpt), compile=True), hal, task)
    assert isinstance(q, LearnedPolicy)
    compiled = q.model
    assert isinstance(compiled, PolicyModel) and compiled.compile_inference
    packed = compiled.packed_unet()
    assert packed.compiled
    from torch._dynamo.utils import counters

    frames = dict(counters["frames"])
    with torch.inference_mode():
        compiled.predict_action(example_obs(compiled), generator=torch.Generator().manual_seed(0))
    assert dict(counters["frames"]) == frames  # nothing left to compile for the first real chunk
    assert compiled.packed_unet() is packed


def test_unknown_names_and_missing_checkpoints(hal: Hal, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(learned, "CHECKPOINT_DIR", tmp_path)  # no shipped checkpoint
    task = get_task("grasping")
    with pytest.raises(app.SetupError, match="policy 'vista-xl' is not available; this build has: auto, expert"):
        app.make_policy(cfg_with(name="vista-xl"), hal, task)
    with pytest.raises(
        app.SetupError, match=r"'dp3' needs policy\.checkpoint: no checkpoint ships for task 'grasping'"
    ):
        app.make_policy(cfg_with(name="dp3"), hal, task)


def test_auto_is_the_shipped_checkpoint_else_the_expert(
    ckpt: Path, hal: Hal, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    task = get_task("grasping")
    assert Config().policy.name == "auto"
    monkeypatch.setattr(learned, "CHECKPOINT_DIR", tmp_path)
    p = app.make_policy(Config(), hal, task)
    assert p.inline and not isinstance(p, LearnedPolicy)  # the task's expert
    for suffix in (".json", ".safetensors"):
        (tmp_path / f"grasping-vista{suffix}").write_bytes(Path(str(ckpt)[: -len(".json")] + suffix).read_bytes())
    q = app.make_policy(Config(), hal, task)
    assert isinstance(q, LearnedPolicy) and q.name == "vista"
    # an explicit variant name without policy.checkpoint takes the shipped one too
    assert isinstance(app.make_policy(cfg_with(name="vista"), hal, task), LearnedPolicy)


def test_run_exits_2_with_one_line_for_a_wrong_checkpoint(tmp_path: Path) -> None:
    other = write_checkpoint(tmp_path / "dp3", variant="dp3")
    cfg = Config.model_validate({"policy": {"name": "vista", "checkpoint": str(other)}, "recorder": {"enabled": False}})
    out, err = io.StringIO(), io.StringIO()
    code = app.run(cfg, Console(out, err))
    assert code == 2
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    assert len(lines) == 1 and "variant dp3, not vista" in lines[0], lines
