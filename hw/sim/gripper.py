"""Simulated parallel gripper with fin-ray-like passive compliant fingers.

:class:`GripperController` plays the gripper firmware inside the physics step: the width
setpoint moves toward the commanded width at no more than the commanded (and configured
maximum) speed, and one position actuator on the coupled finger slides pushes with at most
the commanded (and configured maximum) force. The measured width is the inner distance
between the finger roots; the force estimate is the actuator's force, as a real gripper
estimates it from motor current.

``command_latency_s`` models the transport and firmware delay of a real gripper: a move takes
effect that much sim time after :meth:`GripperController.move` accepted it (commands keep
their order). ``stop`` is not delayed and drops the moves still in flight.

:class:`SimGripper` is the device: calls run on its worker thread with a timeout.
"""

from __future__ import annotations

import asyncio
import collections
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Self, TypeVar

import mujoco
import numpy as np
import structlog

from hw.commands import Approved, require_approved
from hw.config import SimGripperConfig
from hw.errors import HalConfigError, HalConnectionError, HalTimeoutError
from hw.interfaces import Gripper
from hw.registry import BuildContext
from hw.sim.faults import DeviceWorker
from hw.types import DeviceInfo, GripperCommand, GripperFault, GripperState

if TYPE_CHECKING:
    from hw.sim.world import SimWorld

log = structlog.get_logger(__name__)

T = TypeVar("T")

DEFAULT_CALL_TIMEOUT_S = 0.1
# In lockstep, virtual time stands still while a call is outstanding, so a wall-clock timeout
# only has to unblock a call that really hangs; a short one would make results depend on load.
LOCKSTEP_CALL_TIMEOUT_S = 2.0
_MOVING_SPEED = 1e-3  # m/s


class GripperController:
    """The simulated gripper firmware (runs with ``world.lock`` held)."""

    def __init__(self, world: SimWorld, cfg: SimGripperConfig) -> None:
        self.world = world
        self.cfg = cfg
        m = world.model
        self.actuator = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "gripper"))
        if self.actuator < 0:
            raise HalConfigError("the sim scene has no 'gripper' actuator")
        self.target = cfg.width_max
        self.setpoint = cfg.width_max
        self.speed = cfg.max_speed
        self.force = cfg.max_force
        self.fault = GripperFault.NONE
        self.fault_detail = ""
        # moves accepted but not yet in effect: (sim time they take effect, width, speed, force)
        self._pending: collections.deque[tuple[float, float, float, float]] = collections.deque()

    def reset_joints(self) -> None:
        d, w = self.world.data, self.world
        for s in ("left", "right"):
            d.qpos[w.slide_qpos[s]] = self.cfg.width_max / 2
        d.ctrl[self.actuator] = self.cfg.width_max

    def reset(self) -> None:
        self._pending.clear()
        self.target = self.setpoint = self.cfg.width_max
        self.fault = GripperFault.NONE
        self.fault_detail = ""
        self._set_force(self.cfg.max_force)
        self.speed = self.cfg.max_speed
        self.world.data.ctrl[self.actuator] = self.setpoint

    def _set_force(self, force: float) -> None:
        self.force = force
        self.world.model.actuator_forcerange[self.actuator] = (-force, force)

    def _apply(self, width: float, speed: float, force: float) -> None:
        self.speed = speed
        self._set_force(force)
        self.target = width

    def before_step(self) -> None:
        pending = self._pending
        while pending and pending[0][0] <= self.world.time + 1e-9:
            _, width, speed, force = pending.popleft()
            self._apply(width, speed, force)
        err = self.target - self.setpoint
        if err != 0.0:
            step = self.speed * self.world.timestep
            self.setpoint = self.target if abs(err) <= step else self.setpoint + math.copysign(step, err)
            self.world.data.ctrl[self.actuator] = self.setpoint

    # ------------------------------------------------------------------ device calls (worker thread)
    def read_state(self) -> GripperState:
        w = self.world
        with w.lock:
            d = w.data
            width = w.gripper_width()
            speed = float(d.qvel[w.slide_dof["left"]] + d.qvel[w.slide_dof["right"]])
            force = float(-d.actuator_force[self.actuator])  # closing force is positive
            moving = abs(speed) > _MOVING_SPEED or self.setpoint != self.target
            t = w.time
        return GripperState(
            t_host=w.clock.now(),
            t_device=t,
            width=width,
            speed=speed,
            force=force,
            moving=moving,
            fault=self.fault,
            fault_detail=self.fault_detail,
        )

    def move(self, cmd: GripperCommand) -> None:
        for what, v in (("width", cmd.width), ("speed", cmd.speed), ("force", cmd.force)):
            if not math.isfinite(v):
                raise HalConfigError(f"gripper command {what} must be finite, got {v}", device="gripper")
        if cmd.speed <= 0 or cmd.force <= 0:
            raise HalConfigError(
                f"gripper command speed and force must be positive, got speed={cmd.speed} force={cmd.force}",
                device="gripper",
            )
        width = float(np.clip(cmd.width, self.cfg.width_min, self.cfg.width_max))
        speed = min(cmd.speed, self.cfg.max_speed)
        force = min(cmd.force, self.cfg.max_force)
        with self.world.lock:
            latency = self.cfg.command_latency_s
            if latency > 0:
                self._pending.append((self.world.time + latency, width, speed, force))
            else:
                self._apply(width, speed, force)

    def stop(self) -> None:
        with self.world.lock:
            self._pending.clear()
            width = float(np.clip(self.world.gripper_width(), self.cfg.width_min, self.cfg.width_max))
            self.target = self.setpoint = width
            self.world.data.ctrl[self.actuator] = width

    def clear_fault(self) -> None:
        self.fault = GripperFault.NONE
        self.fault_detail = ""


class SimGripper(Gripper):
    """Fin-ray gripper on the simulated world (registry backend ``hw.sim.gripper:SimGripper``)."""

    def __init__(
        self, name: str, cfg: SimGripperConfig, world: SimWorld, call_timeout_s: float = DEFAULT_CALL_TIMEOUT_S
    ) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.world = world
        self.call_timeout_s = call_timeout_s
        self._ctl = world.gripper_ctl
        self._worker: DeviceWorker | None = None

    @classmethod
    def from_config(cls, name: str, cfg: SimGripperConfig, ctx: BuildContext) -> Self:
        from hw.sim.world import world_from_context

        timeout = LOCKSTEP_CALL_TIMEOUT_S if ctx.lockstep else DEFAULT_CALL_TIMEOUT_S
        return cls(name, cfg, world_from_context(ctx), call_timeout_s=timeout)

    @property
    def width_range(self) -> tuple[float, float]:
        return (self.cfg.width_min, self.cfg.width_max)

    @property
    def max_speed(self) -> float:
        return self.cfg.max_speed

    @property
    def max_force(self) -> float:
        return self.cfg.max_force

    @property
    def controller(self) -> GripperController:
        return self._ctl

    def info(self) -> DeviceInfo:
        f = self.cfg.finger
        return DeviceInfo(
            kind="gripper",
            backend="sim",
            model="fin-ray parallel gripper (simulated)",
            serial="sim-gripper",
            extra={"n_links": str(f.n_links), "finger_length_m": f"{f.length:.3f}"},
        )

    async def _open(self) -> None:
        self.world.acquire(self)
        self._worker = DeviceWorker(self.name, self.world.faults, inline=self.world.lockstep)

    async def _close(self) -> None:
        worker, self._worker = self._worker, None
        if worker is not None:
            await asyncio.to_thread(worker.close)
        await asyncio.to_thread(self.world.release, self)

    async def _run(self, what: str, fn: Callable[[], T]) -> T:
        self._check_open()
        worker = self._worker
        if worker is None:
            raise HalConnectionError("gripper worker is not running", device=self.name)
        if self.world.faults.is_active("gripper_timeout"):
            await asyncio.sleep(self.call_timeout_s)
            raise HalTimeoutError(f"{what}: no reply within {self.call_timeout_s:.3g} s", device=self.name)
        return await worker.call(fn, self.call_timeout_s, what)

    async def read_state(self) -> GripperState:
        # The latest status is a copy under the world lock (the serial backends likewise return
        # their polled status slot); faults and injected hangs take the device path.
        faults = self.world.faults
        worker = self._worker
        stuck = worker is not None and worker.stuck
        if stuck or faults.hang_pending(self.name) or faults.is_active("gripper_timeout"):
            return await self._run("read_state", self._ctl.read_state)
        self._check_open()
        return self._ctl.read_state()

    async def move(self, command: Approved[GripperCommand]) -> None:
        cmd = require_approved(command, GripperCommand, self.name)
        await self._run("move", lambda: self._ctl.move(cmd))

    async def stop(self) -> None:
        await self._run("stop", self._ctl.stop)

    async def clear_fault(self) -> None:
        await self._run("clear_fault", self._ctl.clear_fault)
