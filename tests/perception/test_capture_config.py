"""The segmentation training / perception evaluation capture runs the scripted expert.

``policy: auto`` picks the task's shipped learned policy; the capture must not, or the
training frames and the held-out evaluation set would change whenever a checkpoint does.
"""

from __future__ import annotations

from tests.tools_loader import load_tool
from vista_rt.app import policy_label
from vista_rt.policy.learned import shipped_checkpoint


def test_capture_runs_the_expert_on_the_oracle_even_with_a_shipped_grasping_policy() -> None:
    tool = load_tool("train_segnet.py", "train_segnet_tool")
    obj = {"shape": "box", "width": 0.03, "height": 0.05, "position_noise": 0.02}
    cfg = tool.capture_config(50_001, obj)
    assert cfg.task.name == "grasping"
    assert shipped_checkpoint("grasping") is not None  # the case this guards against
    assert policy_label(cfg) == "expert"
    assert cfg.perception.mode == "oracle"
    assert cfg.seed == 50_001
    assert cfg.hal.sim.object.width == 0.03
    assert not cfg.recorder.enabled
