"""Run whole episodes of the service on the simulated HAL, with faults, and read them back."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vista_rt.app import RunSummary, run_episodes
from vista_rt.config import Config
from vista_rt.policy.base import ActionChunk, Observation, Policy
from vista_rt.recording import Recording, open_recording
from vista_rt.runtime.service import EpisodeResult
from vista_rt.safety.watchdog import Level, SafetyEvent


def make_config(tmp_path: Path, **overrides: Any) -> Config:
    # the task's expert, whatever checkpoints ship, on the simulator's oracle VDF: these tests are
    # about the runtime and the experts (test_episode.py runs the vision default on its own)
    data: dict[str, Any] = {
        "recorder": {"out_dir": str(tmp_path / "runs")},
        "policy": {"name": "expert"},
        "perception": {"mode": "oracle"},
    }
    for key, value in overrides.items():
        node = data
        parts = key.split("__")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return Config.model_validate(data)


@dataclass
class Run:
    summary: RunSummary
    recording: Recording | None

    @property
    def result(self) -> EpisodeResult:
        return self.summary.results[0]

    def first_event(self, min_level: Level) -> SafetyEvent:
        for ev in self.result.events:
            if ev.level >= min_level:
                return ev
        raise AssertionError(f"no event at {min_level.name} or above; events: {self.result.events}")


def run(cfg: Config, policy_wrapper: Any = None) -> Run:
    import vista_rt.app as app

    original = app.make_policy
    if policy_wrapper is not None:
        app.make_policy = lambda c, h, t: policy_wrapper(original(c, h, t))  # type: ignore[assignment]
    try:
        summary = asyncio.run(run_episodes(cfg))
    finally:
        app.make_policy = original  # type: ignore[assignment]
    rec = open_recording(summary.recording) if summary.recording else None
    return Run(summary, rec)


class FaultyPolicy:
    """Wraps the scripted controller; after ``after_s`` of episode time it misbehaves."""

    def __init__(self, inner: Policy, after_s: float, mode: str, sleep_s: float = 0.0) -> None:
        self.inner = inner
        self.after_s = after_s
        self.mode = mode
        self.sleep_s = sleep_s
        self.name = f"faulty-{mode}"
        self.inline = mode != "slow"
        self._t0: float | None = None

    def reset(self, seed: int) -> None:
        self._t0 = None
        self.inner.reset(seed)

    def predict(self, obs: Observation) -> ActionChunk:
        if self._t0 is None:
            self._t0 = obs.t
        chunk = self.inner.predict(obs)
        if obs.t - self._t0 < self.after_s:
            return chunk
        if self.mode == "nan":
            chunk.arm_poses = np.full_like(chunk.arm_poses, np.nan)
        elif self.mode == "slow":
            import time

            time.sleep(self.sleep_s)
        return chunk
