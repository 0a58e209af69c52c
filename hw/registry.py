"""Backends chosen by name, imported lazily.

A backend is ``"module:Class"``; the class has a ``from_config(name, cfg, ctx)`` classmethod.
Importing a backend's module happens only when config chooses it, so a machine without
pyrealsense2 runs the simulator fine and gets a one-line error only when it asks for a
RealSense camera.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from hw.config import HalConfig
from hw.errors import BackendUnavailableError, HalConfigError
from hw.interfaces import Arm, Camera, Gripper, Hal

# kind -> backend name -> "module:Class"
BACKENDS: dict[str, dict[str, str]] = {
    "arm": {"sim": "hw.sim.arm:SimArm", "ur3": "hw.ur3.arm:UR3Arm"},
    "gripper": {
        "sim": "hw.sim.gripper:SimGripper",
        "dynamixel": "hw.grippers.dynamixel:DynamixelGripper",
        "robotiq": "hw.grippers.robotiq:RobotiqGripper",
    },
    "camera": {"sim": "hw.sim.camera:SimCamera", "realsense": "hw.realsense.camera:RealSenseCamera"},
    "tactile": {"sim": "hw.sim.tactile:TactileCamera"},  # a Camera of role "tactile"
}

# import name -> pip requirement, for the message when a backend's SDK is missing
SDK_HINTS: dict[str, str] = {
    "rtde_control": "ur-rtde==1.6.5",
    "rtde_receive": "ur-rtde==1.6.5",
    "dashboard_client": "ur-rtde==1.6.5",
    "pyrealsense2": "pyrealsense2==2.54.2.5684 (and the Debian package libusb-1.0-0)",
    "serial": "pyserial",
    "dynamixel_sdk": "dynamixel-sdk",
    "mujoco": "mujoco==4.0.1",
}


class Clock(Protocol):
    """The runtime clock as devices see it: stamps ``t_host`` on everything they return."""

    def now(self) -> float: ...


@dataclass
class BuildContext:
    """Shared by every backend built for one HAL (e.g. the single simulated world)."""

    config: HalConfig
    clock: Clock
    lockstep: bool
    seed: int = 0
    shared: dict[str, Any] = field(default_factory=dict)

    def get_or_create(self, key: str, factory: Callable[[], Any]) -> Any:
        if key not in self.shared:
            self.shared[key] = factory()
        return self.shared[key]


def load_backend(kind: str, backend: str) -> type[Any]:
    table = BACKENDS.get(kind)
    if table is None:
        raise HalConfigError(f"unknown device kind {kind!r}; expected one of {sorted(BACKENDS)}")
    target = table.get(backend)
    if target is None:
        raise HalConfigError(f"unknown {kind} backend {backend!r}; expected one of {sorted(table)}")
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        missing = exc.name or str(exc)
        hint = SDK_HINTS.get(missing.split(".")[0], "")
        extra = f": pip install {hint}" if hint else ""
        raise BackendUnavailableError(
            f"{kind} backend {backend!r} needs the Python module {missing!r}, which is not installed{extra}"
        ) from exc
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise BackendUnavailableError(f"{kind} backend {backend!r}: {module_name} has no {cls_name}")
    return cls  # type: ignore[no-any-return]


_KINDS: dict[str, type[Any]] = {"arm": Arm, "gripper": Gripper, "camera": Camera, "tactile": Camera}


def _build(kind: str, name: str, cfg: Any, ctx: BuildContext) -> Any:
    cls = load_backend(kind, cfg.backend)
    dev = cls.from_config(name, cfg, ctx)
    expected = _KINDS[kind]
    if not isinstance(dev, expected):
        raise HalConfigError(f"{kind} backend {cfg.backend!r} built a {type(dev).__name__}, not a {expected.__name__}")
    return dev


def build_hal(ctx: BuildContext) -> Hal:
    """Construct (not open) every configured device."""
    cfg = ctx.config
    arm: Arm = _build("arm", "arm", cfg.arm, ctx)
    gripper: Gripper = _build("gripper", "gripper", cfg.gripper, ctx)
    cameras: dict[str, Camera] = {"global": _build("camera", "global", cfg.cameras.global_, ctx)}
    if cfg.cameras.wrist is not None:
        cameras["wrist"] = _build("camera", "wrist", cfg.cameras.wrist, ctx)
    if cfg.cameras.tactile is not None:
        cameras["tactile"] = _build("tactile", "tactile", cfg.cameras.tactile, ctx)
    return Hal(arm=arm, gripper=gripper, cameras=cameras, extras=dict(ctx.shared))
