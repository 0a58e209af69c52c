"""Grasp-and-lift on the default tabletop scene (the foundation's task).

Success detection reads simulator ground truth (object pose, finger contacts); it is part of
evaluation, never an input of the policy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

from hw.types import EdgeGroundTruth
from vista_rt.runtime.service import EpisodeOutcome
from vista_rt.tasks.base import MetricSpec, TaskEvaluator

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from vista_rt.config import Config
    from vista_rt.policy.base import Policy

OBJECT = "object"


class GroundTruth(Protocol):
    def edge_ground_truth(self) -> EdgeGroundTruth: ...


class GraspLiftEvaluator:
    """Success: the object ends at least ``min_lift`` above where it started, held by the fingers."""

    def __init__(self, world: GroundTruth, lift_height: float, object_name: str = OBJECT) -> None:
        self.world = world
        self.min_lift = 0.5 * lift_height
        self.object_name = object_name
        self._z0 = float("nan")

    def _object_z(self, gt: EdgeGroundTruth) -> float:
        pose = gt.object_poses.get(self.object_name)
        if pose is None:
            raise KeyError(f"ground truth has no object named {self.object_name!r}; has {sorted(gt.object_poses)}")
        return float(pose[2])

    def start(self) -> None:
        self._z0 = self._object_z(self.world.edge_ground_truth())

    def tick(self, now: float) -> None:
        return None

    def finish(self, chunk_done: bool, reason: str) -> EpisodeOutcome:
        gt = self.world.edge_ground_truth()
        lift = self._object_z(gt) - self._z0
        metrics = {"success": 0.0, "lift_m": lift, "final_width_m": gt.width, "in_contact": float(gt.in_contact)}
        if lift >= self.min_lift and gt.in_contact:
            metrics["success"] = 1.0
            return EpisodeOutcome(True, f"lifted {lift * 100:.1f} cm and held", metrics)
        if not chunk_done:
            return EpisodeOutcome(False, reason, metrics)
        if lift < self.min_lift and gt.in_contact:
            return EpisodeOutcome(False, f"object slipped: lifted only {lift * 100:.1f} cm", metrics)
        if not gt.in_contact and lift > 0.01:
            return EpisodeOutcome(False, "object dropped after lift", metrics)
        return EpisodeOutcome(False, f"closed to {gt.width * 100:.1f} cm and lifted empty", metrics)


class GraspingTask:
    """Grasp the default object and lift it (``hal.sim.object`` sets its size, mass, friction)."""

    name = "grasping"
    metrics = (MetricSpec("success", "SR"), MetricSpec("lift_m", "lift (m)", "mean"))

    def variant_names(self) -> list[str]:
        return ["default"]

    def seen_variants(self) -> list[str]:
        return ["default"]

    def disturbances(self) -> list[str]:
        return []

    def scene_elements(self, cfg: Config) -> list[Any]:
        return []

    def expert(self, cfg: Config, hal: Hal) -> Policy:
        from vista_rt.policy.scripted import scripted_grasp_for

        return scripted_grasp_for(cfg, hal)

    def evaluator(self, cfg: Config, world: Any) -> TaskEvaluator:
        return GraspLiftEvaluator(world, cfg.task.lift_height)
