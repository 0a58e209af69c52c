"""Simulated HAL on MuJoCo: a real backend with the UR3's limits and safety behaviour, a
fin-ray-like compliant gripper and RealSense-like RGB-D cameras, all on one shared world.

Registry backends: ``hw.sim.arm:SimArm``, ``hw.sim.gripper:SimGripper``,
``hw.sim.camera:SimCamera``. The world (:class:`hw.sim.world.SimWorld`) is created once per
HAL build through ``BuildContext.get_or_create("sim_world", ...)``.
"""

import os

# Offscreen rendering on a headless machine: EGL unless the user chose (osmesa works too).
# MuJoCo reads this once, at import, so it is set before hw.sim imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

from hw.sim.scene import GripperGeometry, SceneElement
from hw.sim.world import SimWorld, world_from_context

__all__ = ["GripperGeometry", "SceneElement", "SimWorld", "world_from_context"]
