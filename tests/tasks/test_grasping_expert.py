"""Cross-Scale Object Grasping: the scripted expert on a small seeded batch of full episodes.

Each case is one lockstep episode of the whole service (cameras, oracle perception, guard,
watchdog) on a fixed seed, so it is deterministic. The 50-episode success rate is measured by
``tools/expert_success.py`` and reported in the README, not here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.hil.harness import make_config, run
from vista_rt.policy.base import ActionChunk, Observation
from vista_rt.policy.scripted import ScriptedGrasp
from vista_rt.runtime.service import EpisodeResult

pytestmark = [pytest.mark.slow]


class Spy:
    """Passes the expert through and notes the opening at which it starts to lift."""

    def __init__(self, inner: Any) -> None:
        if not isinstance(inner, ScriptedGrasp):
            raise TypeError(f"expected the scripted grasp expert, got {type(inner).__name__}")
        self.inner = inner
        self.name = inner.name
        self.inline = inner.inline
        self.lift_widths: list[float] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def predict(self, obs: Observation) -> ActionChunk:
        chunk = self.inner.predict(obs)
        if chunk.label == "lift" and not self.lift_widths:
            self.lift_widths.append(obs.gripper[-1].width)
        return chunk


def episode(tmp_path: Path, variant: str, seed: int, disturbance: str | None = None) -> tuple[EpisodeResult, Spy]:
    cfg = make_config(
        tmp_path,
        recorder__enabled=False,
        seed=seed,
        task__variants=[variant],
        task__disturbance=disturbance,
        # a loaded CI machine can stall device calls in wall time; lockstep physics does not care
        runtime__watchdog__device_timeout_s=2.0,
    )
    spies: list[Spy] = []

    def wrap(policy: Any) -> Spy:
        spies.append(Spy(policy))
        return spies[-1]

    res = run(cfg, policy_wrapper=wrap).result
    return res, spies[0]


def test_heavy_slippery_box_needs_a_firmer_grip_and_gets_one(tmp_path: Path) -> None:
    res, spy = episode(tmp_path, "box-6cm", seed=1)
    assert res.success, res.reason
    assert res.metrics["fall_off"] == 0.0
    # the gentle first target slipped (seen on the test lift): the target was raised
    assert spy.inner.energy_target > spy.inner.p.grip_energy
    assert spy.lift_widths and spy.lift_widths[0] > 0.04


def test_tofu_is_carried_without_crushing(tmp_path: Path) -> None:
    res, spy = episode(tmp_path, "tofu", seed=1)
    assert res.success, res.reason
    assert res.metrics["damage"] == 0.0 and res.metrics["fall_off"] == 0.0
    assert res.metrics["fragile_peak"] < 6.0
    assert spy.inner.energy_target > spy.inner.p.grip_energy  # it slipped first, then held


def test_card_is_carried_uncreased_at_the_gentle_target(tmp_path: Path) -> None:
    res, spy = episode(tmp_path, "card", seed=0)
    assert res.success, res.reason
    assert res.metrics["damage"] == 0.0
    assert spy.inner.energy_target == spy.inner.p.grip_energy  # never had a reason to squeeze harder


def test_thinnest_unseen_object_closes_far_beyond_the_training_widths(tmp_path: Path) -> None:
    res, spy = episode(tmp_path, "cylinder-1cm", seed=0)
    assert res.success, res.reason
    assert spy.lift_widths and spy.lift_widths[0] < 0.01  # closed by increments until the energy said so


def test_knocked_object_is_grasped_again(tmp_path: Path) -> None:
    res, _ = episode(tmp_path, "cylinder-2cm", seed=0, disturbance="knock")
    assert res.success, res.reason
    assert res.metrics["knocks"] == 1.0 and res.metrics["regrasps"] >= 1.0
    assert res.metrics["fall_off"] == 0.0
    assert "re-grasp" in res.reason
