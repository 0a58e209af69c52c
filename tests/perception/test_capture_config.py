"""The segmentation training / perception evaluation capture runs the scripted expert.

``policy: auto`` picks the task's shipped learned policy; the capture must not, or the
training frames and the held-out evaluation set would change whenever a checkpoint does.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from vista_rt.app import policy_label
from vista_rt.policy.learned import shipped_checkpoint

REPO = Path(__file__).resolve().parents[2]


def _load_tool() -> ModuleType:
    name = "train_segnet_tool"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "train_segnet.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


def test_capture_runs_the_expert_on_the_oracle_even_with_a_shipped_grasping_policy() -> None:
    tool = _load_tool()
    obj = {"shape": "box", "width": 0.03, "height": 0.05, "position_noise": 0.02}
    cfg = tool.capture_config(50_001, obj)
    assert cfg.task.name == "grasping"
    assert shipped_checkpoint("grasping") is not None  # the case this guards against
    assert policy_label(cfg) == "expert"
    assert cfg.perception.mode == "oracle"
    assert cfg.seed == 50_001
    assert cfg.hal.sim.object.width == 0.03
    assert not cfg.recorder.enabled
