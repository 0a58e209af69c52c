"""What a task is to the service: scene, expert, success detection, metrics.

A task contributes scene elements to the simulated world (built once per run), picks and
randomises its variant at every episode reset (through its elements' ``reset`` hooks), provides
a scripted expert that fills the policy slot, and an evaluator that watches each episode
through simulator ground truth (``tick`` is called once per runtime tick, after the command)
and decides success, failure reason and metrics at the end. Evaluators are the only place that
reads ground truth besides the named oracle perception; policies never do.

Tasks register by name in :data:`TASKS` (lazy imports: ``"module:Class"``).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from vista_rt.runtime.service import EpisodeOutcome

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from vista_rt.config import Config
    from vista_rt.policy.base import Policy

TASKS: dict[str, str] = {
    "grasping": "vista_rt.tasks.grasping:GraspingTask",
    "calligraphy": "vista_rt.tasks.calligraphy:CalligraphyTask",
    "cap-unscrewing": "vista_rt.tasks.cap:CapUnscrewingTask",
}


@dataclass(frozen=True, slots=True)
class MetricSpec:
    """How a per-episode metric is aggregated into the results table."""

    key: str  # key in EpisodeOutcome.metrics
    label: str  # column header, e.g. "SR"
    kind: str = "rate"  # "rate" (mean of 0/1, shown in %), "mean", "median"


class TaskEvaluator(Protocol):
    def start(self) -> None: ...

    def tick(self, now: float) -> None: ...

    def finish(self, chunk_done: bool, reason: str) -> EpisodeOutcome: ...


class Task(Protocol):
    name: str

    @property
    def metrics(self) -> Sequence[MetricSpec]: ...

    @property
    def time_limit_s(self) -> float:
        """Episode time limit when ``task.time_limit_s`` is not set."""
        ...

    def variant_names(self) -> Sequence[str]:
        """Every variant (object, cap diameter, brush + platform, ...) the task can draw."""
        ...

    def seen_variants(self) -> Sequence[str]:
        """The paper's training set; the other variants are "unseen"."""
        ...

    def default_variants(self) -> Sequence[str]:
        """What an empty ``task.variants`` runs (grasping: [] = the configured ``hal.sim.object``)."""
        ...

    def disturbances(self) -> Sequence[str]:
        """Task-level disturbance names accepted in ``task.disturbance``."""
        ...

    def scene_elements(self, cfg: Config) -> list[Any]:
        """``hw.sim.scene.SceneElement`` list for the simulated world ([] = default tabletop).

        The elements' ``reset(world, rng)`` hooks draw this episode's variant from
        :func:`resolve_variants` ``(self, cfg.task.variants)`` with the world's seeded rng.
        """
        ...

    def expert(self, cfg: Config, hal: Hal) -> Policy: ...

    def evaluator(self, cfg: Config, world: Any) -> TaskEvaluator: ...


def get_task(name: str) -> Task:
    target = TASKS.get(name)
    if target is None:
        raise ValueError(f"unknown task {name!r}; expected one of: {', '.join(sorted(TASKS))}")
    module, _, cls = target.partition(":")
    task: Task = getattr(importlib.import_module(module), cls)()
    return task


def resolve_variants(task: Task, requested: Sequence[str]) -> list[str]:
    """Expand a variant selection into variant names, in the task's order of request.

    ``seen`` / ``unseen`` are the paper's training and held-out sets, ``all`` every variant, and
    a task may name further sets in ``variant_groups()`` (cap unscrewing: ``min-scale``,
    ``max-scale``). An empty selection means the task's ``default_variants()`` (the training
    set; grasping: none, i.e. the configured ``hal.sim.object``)."""
    names = list(task.variant_names())
    if not requested:
        return list(task.default_variants())
    groups: dict[str, tuple[str, ...]] = dict(getattr(task, "variant_groups", dict)())
    out: list[str] = []
    seen = list(task.seen_variants())
    for r in requested:
        if r == "seen":
            out += seen
        elif r == "unseen":
            out += [n for n in names if n not in seen]
        elif r == "all":
            out += names
        elif r in groups:
            out += list(groups[r])
        elif r in names:
            out.append(r)
        else:
            sets = ", ".join(["seen", "unseen", "all", *groups])
            raise ValueError(f"task {task.name!r} has no variant {r!r}; expected {sets} or one of: {', '.join(names)}")
    if not out:
        raise ValueError(f"task {task.name!r}: the variant selection {list(requested)} is empty")
    return list(dict.fromkeys(out))
