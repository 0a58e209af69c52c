"""The checkpoints that ship with the package load against the default configuration of their task."""

from __future__ import annotations

import json

import pytest

from vista_rt.config import Config
from vista_rt.learning.checkpoint import load_checkpoint
from vista_rt.policy import learned

SHIPPED = sorted(p.name.removesuffix("-vista.json") for p in learned.CHECKPOINT_DIR.glob("*-vista.json"))


def test_every_task_ships_a_vista_checkpoint() -> None:
    for task in ("grasping", "calligraphy", "cap-unscrewing"):
        assert task in SHIPPED
        assert learned.shipped_checkpoint(task) is not None
    assert learned.shipped_checkpoint("no-such-task") is None
    # the training state (optimiser, EMA bookkeeping) stays out of the package
    assert not list(learned.CHECKPOINT_DIR.glob("*.train.safetensors"))


@pytest.mark.parametrize("task", SHIPPED)
def test_a_shipped_checkpoint_fits_its_task_default_config(task: str) -> None:
    path = learned.shipped_checkpoint(task)
    assert path is not None, f"{task}-vista.json ships without its weights"
    meta = json.loads(path.read_text())
    assert meta["variant"] == "vista" and meta["task"] == task
    cfg = Config.model_validate({"task": {"name": task}})
    policy = learned.load_learned_policy(cfg, "vista", path)
    assert policy.name == "vista"
    model, _ = load_checkpoint(path)
    assert sum(p.numel() for p in model.parameters()) > 0
