"""Helpers for the simulated-HAL tests: a stepping clock, HAL builders, approvals."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any, TypeVar

import numpy as np

from hw.commands import Approved, EpochSource, claim_guard_key
from hw.config import HalConfig
from hw.interfaces import Hal, ServoCommand
from hw.registry import BuildContext, build_hal
from hw.sim.world import SimWorld
from hw.types import GripperCommand, Waypoint

T = TypeVar("T")
C = TypeVar("C")


class StepClock:
    """A lockstep clock for tests: ``advance(dt)`` moves time and steps the world to it."""

    def __init__(self) -> None:
        self.t = 0.0
        self.world: SimWorld | None = None

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt
        if self.world is not None:
            self.world.step_until(self.t)


def hal_config(**sections: Any) -> HalConfig:
    return HalConfig.model_validate(sections)


def build(cfg: HalConfig | None = None, seed: int = 0) -> tuple[Hal, SimWorld, StepClock]:
    clock = StepClock()
    ctx = BuildContext(config=cfg or HalConfig(), clock=clock, lockstep=True, seed=seed)
    hal = build_hal(ctx)
    world = ctx.shared["sim_world"]
    assert isinstance(world, SimWorld)
    clock.world = world
    return hal, world, clock


class Guard:
    """Stands in for the safety guard: makes Approved commands (tests only)."""

    def __init__(self) -> None:
        self.source = EpochSource()
        self._key = claim_guard_key()

    def approve(self, cmd: C) -> Approved[C]:
        return Approved(cmd, epoch=self.source.epoch, source=self.source, _key=self._key)

    def trip(self) -> None:
        self.source.bump(self._key)

    def servo(self, *waypoints: tuple[float, np.ndarray[Any, Any]]) -> Approved[ServoCommand]:
        return self.approve(ServoCommand(tuple(Waypoint(t, np.asarray(p, dtype=float)) for t, p in waypoints)))

    def grip(self, width: float, speed: float = 0.1, force: float = 20.0) -> Approved[GripperCommand]:
        return self.approve(GripperCommand(width=width, speed=speed, force=force))


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)
