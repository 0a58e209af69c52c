"""A tiny training run: the loss falls, runs are deterministic and resumable, checkpoints
round-trip and refuse what does not fit."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from tests.learning.synth import TINY_MODEL, write_dataset
from vista_rt.config import Config
from vista_rt.learning.checkpoint import CheckpointError, checkpoint_files, load_checkpoint, read_meta
from vista_rt.learning.data import SequenceSampler, load_demonstrations
from vista_rt.learning.ema import ema_decay
from vista_rt.learning.trainer import TrainConfig, TrainError, lr_at, train
from vista_rt.policy.model import example_obs
from vista_rt.policy.variants import get_variant


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("train") / "ds")


def config(dataset: Path, out: Path, **kw: object) -> TrainConfig:
    base: dict[str, object] = {
        "task": "grasping", "variant": "vista", "dataset": dataset, "out": out, "steps": 60, "batch_size": 16,
        "lr": 3e-3, "val_every": 30, "progress": False, "model": dict(TINY_MODEL), "seed": 1,
    }  # fmt: skip
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def fixed_loss(model: torch.nn.Module, dataset: Path) -> float:
    spec = get_variant("vista")
    demos = load_demonstrations(dataset, spec)
    s = SequenceSampler(demos, range(demos.n_episodes), spec, horizon=16, n_obs_steps=2, vdf_horizon=4)
    batch = s.torch_batch(range(len(s)), "cpu")
    with torch.no_grad():
        return float(model.compute_loss(batch, torch.Generator().manual_seed(0)))  # type: ignore[operator]


def test_training_lowers_the_loss_and_writes_a_checkpoint(dataset: Path, tmp_path: Path) -> None:
    cfg = config(dataset, tmp_path / "run")
    result = train(replace(cfg, steps=1))
    before = fixed_loss(load_checkpoint(result.checkpoint)[0], dataset)
    result = train(replace(cfg, overwrite=True))
    model, meta = load_checkpoint(result.checkpoint)
    after = fixed_loss(model, dataset)
    assert after < 0.5 * before
    assert result.val_loss is not None and [h["step"] for h in result.history] == [30, 60]
    assert meta.variant == "vista" and meta.task == "grasping" and meta.model.cloud_points == 32
    assert meta.dataset["hash"].startswith("sha256:") and meta.dataset["episodes"] == 4
    assert len(meta.dataset["val_episodes"]) == 1 and meta.train["seed"] == 1 and meta.train["steps"] == 60
    assert meta.convert["points"] == 32 and meta.metrics["step"] == 60
    assert set(meta.normaliser) == {"action", "state", "point_cloud", "vdf"}
    assert "torch" in meta.code and "git_commit" in meta.code
    assert not model.training


def test_training_is_deterministic_and_resumes_exactly(dataset: Path, tmp_path: Path) -> None:
    cfg = config(dataset, tmp_path / "a", steps=8, val_every=4, batch_size=8, variant="dp3-wrist")
    train(cfg)
    train(replace(cfg, out=tmp_path / "b", stop_at=4))
    assert read_meta(tmp_path / "b").metrics["step"] == 4
    train(replace(cfg, out=tmp_path / "b", resume=True))
    a, _ = load_checkpoint(tmp_path / "a")
    b, meta_b = load_checkpoint(tmp_path / "b")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    assert meta_b.metrics["step"] == 8
    with pytest.raises(TrainError, match="at step 8, --steps 8 asks for no more"):
        train(replace(cfg, out=tmp_path / "b", resume=True))
    with pytest.raises(TrainError, match="exists \\(pass --resume"):
        train(cfg)
    with pytest.raises(TrainError, match="its seed 1 differs from 2"):
        train(replace(cfg, out=tmp_path / "b", resume=True, steps=12, seed=2))
    with pytest.raises(TrainError, match="no checkpoint with training state"):
        train(replace(cfg, out=tmp_path / "c", resume=True))


def test_checkpoint_round_trip_gives_the_same_actions(dataset: Path, tmp_path: Path) -> None:
    result = train(config(dataset, tmp_path / "run", steps=2, val_every=2, batch_size=4))
    model, _ = load_checkpoint(result.checkpoint)
    obs = example_obs(model, batch=2)
    a = model.predict_action(obs, torch.Generator().manual_seed(3))
    weights, meta_path, _ = checkpoint_files(meta_path_stem(result.checkpoint))
    for ref in (meta_path, weights, tmp_path / "run", meta_path_stem(result.checkpoint)):
        again, _ = load_checkpoint(ref)
        assert torch.equal(again.predict_action(obs, torch.Generator().manual_seed(3)), a)


def meta_path_stem(meta_path: Path) -> Path:
    return meta_path.with_name(meta_path.name.removesuffix(".json"))


def test_mismatching_or_broken_checkpoints_are_refused(dataset: Path, tmp_path: Path) -> None:
    result = train(config(dataset, tmp_path / "run", steps=1, val_every=1, batch_size=4))
    stem = meta_path_stem(result.checkpoint)
    weights, meta_path, _ = checkpoint_files(stem)
    original = json.loads(meta_path.read_text())

    def edited(**changes: object) -> None:
        meta_path.write_text(json.dumps({**original, **changes}))

    edited(variant="dp3-wrist")
    with pytest.raises(CheckpointError, match="weights of variant 'vista', the metadata says 'dp3-wrist'"):
        load_checkpoint(stem)
    edited(model={**original["model"], "def_layers": 2})
    with pytest.raises(CheckpointError, match=r"weights do not fit the model .* tensors missing"):
        load_checkpoint(stem)
    edited(model={**original["model"], "down_dims": [16, 64]})
    with pytest.raises(CheckpointError, match=r"shape mismatch \(file vs model\)"):
        load_checkpoint(stem)
    edited(variant="vista-xl")
    with pytest.raises(CheckpointError, match="unknown variant 'vista-xl'"):
        load_checkpoint(stem)
    edited(version=99)
    with pytest.raises(CheckpointError, match="checkpoint version 99, this build reads 1"):
        load_checkpoint(stem)
    edited(format="something-else")
    with pytest.raises(CheckpointError, match="format 'something-else'"):
        load_checkpoint(stem)
    meta_path.write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable checkpoint metadata"):
        load_checkpoint(stem)
    edited()
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt weights file"):
        load_checkpoint(stem)
    weights.unlink()
    with pytest.raises(CheckpointError, match="checkpoint weights not found"):
        load_checkpoint(stem)
    with pytest.raises(CheckpointError, match="metadata not found"):
        load_checkpoint(tmp_path / "none.json")


def test_check_against_the_config(dataset: Path, tmp_path: Path) -> None:
    result = train(config(dataset, tmp_path / "run", steps=1, val_every=1, batch_size=4))
    meta = read_meta(result.checkpoint)
    base = Config()
    cfg = base.model_copy(update={"perception": base.perception.model_copy(update={"n_points": 8})})
    meta.check_against(cfg, "vista")
    meta.check_against(cfg.model_copy(update={"perception": cfg.perception.model_copy(update={"horizon": 4})}))
    cases = [
        (cfg, "dp3", "variant vista, not dp3"),
        (cfg.model_copy(update={"task": cfg.task.model_copy(update={"name": "calligraphy"})}), None, "task grasping"),
        (cfg.model_copy(update={"policy": cfg.policy.model_copy(update={"n_obs_steps": 3})}), None, "n_obs_steps 2"),
        (cfg.model_copy(update={"perception": cfg.perception.model_copy(update={"horizon": 8})}), None, "VDF window 4"),
        (base, None, "8 VDF points, the config has perception.n_points 16"),
        (cfg.model_copy(update={"policy": cfg.policy.model_copy(update={"n_action_steps": 16})}), None, "holds 15"),
    ]
    for c, variant, message in cases:
        with pytest.raises(CheckpointError, match=message):
            meta.check_against(c, variant)


def test_schedules() -> None:
    assert lr_at(0, 1.0, 10, 100) == pytest.approx(0.1)
    assert lr_at(9, 1.0, 10, 100) == pytest.approx(1.0)
    assert lr_at(10, 1.0, 10, 100) == pytest.approx(1.0)
    assert lr_at(55, 1.0, 10, 100) == pytest.approx(0.5)
    assert lr_at(100, 1.0, 10, 100) == pytest.approx(0.0)
    assert ema_decay(0) == ema_decay(1) == 0.0
    assert ema_decay(2) == pytest.approx(1 - 2**-0.75)
    assert ema_decay(10**9) == 0.9999
