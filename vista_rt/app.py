"""``vista-rt run``: build the HAL from config, run episodes, print results and latencies."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, cast

import structlog

from hw.errors import HalConfigError, HalError
from hw.interfaces import Hal
from hw.registry import BuildContext, build_hal
from hw.types import EdgeGroundTruth
from vista_rt.config import Config
from vista_rt.latency import NO_CALIBRATION, LatencyError, load_latency
from vista_rt.perception.base import Perception
from vista_rt.perception.oracle import OraclePerception
from vista_rt.policy.base import Policy
from vista_rt.policy.scripted import scripted_grasp_for
from vista_rt.runtime.clock import Clock, LockstepClock, RealClock
from vista_rt.runtime.heap import GC_STAGE, QuietHeap
from vista_rt.runtime.service import Episode, EpisodeResult, EpisodeSink, Evaluator, FrameFilter
from vista_rt.runtime.stats import StageTable
from vista_rt.safety.guard import SafetyGuard
from vista_rt.safety.watchdog import Level, Watchdog
from vista_rt.tasks.base import Task, get_task

log = structlog.get_logger(__name__)

EXIT_OK = 0
EXIT_TASK_FAILED = 1
EXIT_USAGE = 2
EXIT_HAL = 3
EXIT_SAFETY = 4


class SimWorldLike(Protocol):
    """What the service uses of :class:`hw.sim.world.SimWorld` (kept structural: app does not
    import the simulator, so a hardware-only install never loads MuJoCo)."""

    def edge_ground_truth(self) -> EdgeGroundTruth: ...

    def tcp_to_fingertip(self) -> float: ...

    def step_until(self, t: float) -> None: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...

    def reset(self, seed: int | None = None) -> None: ...


def sim_world(hal: Hal) -> SimWorldLike | None:
    world = hal.extras.get("sim_world")
    return cast(SimWorldLike, world) if world is not None else None


class SetupError(ValueError):
    """A configuration that validates but cannot be run (e.g. oracle perception on hardware)."""


@dataclass
class RunSummary:
    results: list[EpisodeResult] = field(default_factory=list)
    stats: StageTable = field(default_factory=StageTable)
    wall_s: float = 0.0
    recording: str | None = None

    @property
    def exit_code(self) -> int:
        if any(r.level >= Level.STOP for r in self.results):
            return EXIT_SAFETY
        if not self.results or not all(r.success for r in self.results):
            return EXIT_TASK_FAILED
        return EXIT_OK


def make_clock(cfg: Config) -> Clock:
    return LockstepClock() if cfg.runtime.time_mode == "lockstep" else RealClock()


def make_perception(cfg: Config, hal: Hal) -> Perception:
    """``perception.mode``: ``vision`` (the engine on the wrist camera), ``oracle`` (simulator
    ground truth, sim only: for ablations and for datasets that isolate the policy), or
    ``auto``: vision whenever the HAL has a wrist camera, else the oracle in simulation."""
    mode = cfg.perception.mode
    world = sim_world(hal)
    has_wrist = hal.cameras.get("wrist") is not None
    if mode == "vision" or (mode == "auto" and has_wrist):
        if not has_wrist:
            raise SetupError("perception.mode 'vision' needs a wrist camera (hal.cameras.wrist is not configured)")
        from vista_rt.perception.engine import build_vision_perception

        try:
            return build_vision_perception(cfg, hal)
        except (ValueError, OSError) as exc:
            raise SetupError(f"vision perception: {' '.join(str(exc).split())}") from exc
    if world is None:
        raise SetupError(
            "perception on real hardware needs the wrist camera (hal.cameras.wrist) and perception.mode "
            "'vision' or 'auto'; 'oracle' reads simulator ground truth and is refused on real devices"
        )
    if mode == "auto":
        log.info("perception.auto_oracle", reason="no wrist camera configured; using the sim oracle")
    return OraclePerception(world, cfg.perception.n_points, cfg.perception.energy)


_AUTO_LOGGED: set[tuple[str, str]] = set()


def policy_label(cfg: Config) -> str:
    """What ``policy.name`` stands for, for reports: ``auto`` resolved to ``vista`` or
    ``expert``; a learned variant with its checkpoint file's name."""
    from vista_rt.policy.learned import shipped_checkpoint
    from vista_rt.policy.variants import VARIANTS

    name = cfg.policy.name
    if name == "auto":
        return "vista (shipped)" if shipped_checkpoint(cfg.task.name) is not None else "expert"
    if name in VARIANTS:
        path = cfg.policy.checkpoint or shipped_checkpoint(cfg.task.name)
        return f"{name} ({Path(path).name})" if path is not None else name
    return name


def make_policy(cfg: Config, hal: Hal, task: Task) -> Policy:
    """``policy.name``: ``auto`` (the task's shipped VISTA checkpoint if there is one, else the
    task's expert), ``expert``, ``scripted-grasp``, a learned variant name (``vista``, ``dp3``,
    ...; see :data:`vista_rt.policy.variants.VARIANTS`) loaded from ``policy.checkpoint`` or the
    task's shipped checkpoint, or a checkpoint path (its variant is the one it was trained as).
    A checkpoint that does not match the variant, the task or the config's shapes is refused
    with one line (:class:`SetupError`)."""
    from vista_rt.policy.variants import VARIANTS

    name = cfg.policy.name
    if name == "auto":
        from vista_rt.policy.learned import shipped_checkpoint

        shipped = shipped_checkpoint(task.name)
        choice = "vista" if shipped is not None else "expert"
        if (task.name, choice) not in _AUTO_LOGGED:
            _AUTO_LOGGED.add((task.name, choice))
            log.info("policy.auto", task=task.name, policy=choice, checkpoint=str(shipped) if shipped else None)
        if shipped is None:
            return task.expert(cfg, hal)
        return _learned(cfg, "vista", shipped)
    if name == "expert":
        return task.expert(cfg, hal)
    if name == "scripted-grasp":
        return scripted_grasp_for(cfg, hal)
    if name in VARIANTS:
        path = cfg.policy.checkpoint
        if path is None:
            from vista_rt.policy.learned import shipped_checkpoint

            path = shipped_checkpoint(task.name)
            if path is None:
                raise SetupError(f"policy {name!r} needs policy.checkpoint: no checkpoint ships for task {task.name!r}")
        return _learned(cfg, name, path)
    if name.endswith((".json", ".safetensors")) or Path(name).exists():
        return _learned(cfg, None, Path(name))  # ``--policy PATH``: the checkpoint names its variant
    raise SetupError(
        f"policy {name!r} is not available; this build has: auto, expert, scripted-grasp, {', '.join(VARIANTS)}"
    )


def _learned(cfg: Config, variant: str | None, path: Path) -> Policy:
    from vista_rt.policy.learned import load_learned_policy

    try:
        return load_learned_policy(cfg, variant, path)
    except (ValueError, RuntimeError) as exc:  # CheckpointError (a ValueError), shape checks, policy.compile
        raise SetupError(" ".join(str(exc).split())) from exc


@contextlib.asynccontextmanager
async def open_hal(cfg: Config, clock: Clock, task: Task | None = None) -> AsyncIterator[Hal]:
    """Build and open every device; close them all on exit, whatever happened."""
    ctx = BuildContext(config=cfg.hal, clock=clock, lockstep=cfg.runtime.time_mode == "lockstep", seed=cfg.seed)
    if task is not None and cfg.hal.is_sim:
        ctx.shared["sim_elements"] = task.scene_elements(cfg)
    hal = build_hal(ctx)
    world = sim_world(hal)
    async with contextlib.AsyncExitStack() as stack:
        # the arm opens last: its robot-side watchdog runs from open on, and nothing kicks it
        # while slower devices (a RealSense pipeline takes ~1 s) are still starting
        for dev in sorted(hal.devices(), key=lambda d: d.kind == "arm"):
            await stack.enter_async_context(dev)
        if world is not None:
            if isinstance(clock, LockstepClock):
                clock.bind(world.step_until)
            else:
                world.start()
                stack.callback(world.stop)
            stack.callback(world.close)
        yield hal


class _NullSink:
    def append(self, stream: str, t: float, **fields: Any) -> None:
        return None


@dataclass
class _Rig:
    """What one stretch of episodes runs against: the clock, the open devices, perception,
    policy and the safety chain. On hardware one rig serves the whole run; in simulation every
    episode gets a new one (see :func:`run_episodes`)."""

    clock: Clock
    hal: Hal
    world: SimWorldLike | None
    perception: Perception
    policy: Policy
    guard: SafetyGuard
    watchdog: Watchdog


@contextlib.asynccontextmanager
async def _open_rig(
    cfg: Config, task: Task, seed: int, current: dict[str, Episode], policy: Policy | None
) -> AsyncIterator[_Rig]:
    """Open the devices (the sim built from ``seed``) and everything that acts on them;
    ``policy``, when given, is reused (a learned policy holds no device)."""
    clock = make_clock(cfg)
    async with open_hal(cfg.model_copy(update={"seed": seed}), clock, task) as hal:
        world = sim_world(hal)
        perception = make_perception(cfg, hal)
        if policy is None:
            policy = make_policy(cfg, hal, task)
        g = hal.gripper
        guard = SafetyGuard(cfg.safety, hal.arm.limits, g.width_range, g.max_speed, g.max_force)

        async def stopper(level: Level, reason: str) -> None:
            with contextlib.suppress(HalError, TimeoutError):
                async with asyncio.timeout(cfg.runtime.watchdog.device_timeout_s):
                    await hal.arm.stop()

        def on_event(ev: Any) -> None:
            ep = current.get("ep")
            if ep is not None:
                ep.on_safety_event(ev)

        watchdog = Watchdog(cfg.runtime, guard, clock, stopper, on_event)
        for dev in hal.devices():
            watchdog.watch_device(dev.name, dev.kind)
            dev.subscribe_faults(watchdog.on_device_fault)
        await hal.arm.set_watchdog(cfg.runtime.watchdog.arm_watchdog_hz)
        yield _Rig(clock, hal, world, perception, policy, guard, watchdog)


def _holds_no_device(policy: Policy) -> bool:
    from vista_rt.policy.learned import LearnedPolicy

    return isinstance(policy, LearnedPolicy)


async def run_episodes(cfg: Config, *, on_result: Any = None, frame_filter: FrameFilter | None = None) -> RunSummary:
    """Run ``cfg.episodes`` episodes, episode i with seed ``cfg.seed + i``.

    In simulation every episode runs in a new world: new physics at time 0, devices (and their
    noise generators) built from the episode's seed, a new clock, perception and safety chain;
    only a learned policy (loaded once) and the run's statistics and recorder carry over. So an
    episode's outcome depends on its seed alone, not on the episodes run before it: seed 5005
    run alone replays what it did as the sixth episode of a run from 5000. On hardware the
    devices stay open for the whole run and a latched stop ends it."""
    summary = RunSummary()
    wall0 = time.perf_counter()
    recorder = None
    if cfg.recorder.enabled:
        from vista_rt.recorder import Recorder

        recorder = Recorder.for_run(cfg)
        summary.recording = str(recorder.path)
    task = get_task(cfg.task.name)
    latency = NO_CALIBRATION
    if cfg.runtime.latency_file is not None:
        try:
            latency = load_latency(cfg.runtime.latency_file)
        except LatencyError as exc:
            raise SetupError(str(exc)) from exc
        for line in latency.mismatches(cfg.hal):
            if not cfg.hal.is_sim:
                raise SetupError(f"runtime.latency_file: {line} (recalibrate with tools/calibrate_latency.py)")
            log.warning("latency.mismatch", detail=line)
    fresh = cfg.hal.is_sim
    heap = QuietHeap(summary.stats.stage(GC_STAGE))
    current: dict[str, Episode] = {}
    try:
        async with contextlib.AsyncExitStack() as heap_scope:
            heap_scope.enter_context(heap)
            # holds the open rig; closed before the next one opens, and at the end (before the heap)
            rig_scope = await heap_scope.enter_async_context(contextlib.AsyncExitStack())
            rig: _Rig | None = None
            kept: Policy | None = None
            for i in range(cfg.episodes):
                seed = cfg.seed + i
                if rig is None or fresh:
                    if rig is not None:
                        await rig_scope.aclose()
                        heap.refreeze()  # the previous world's cycles collected, between episodes
                    rig = await rig_scope.enter_async_context(_open_rig(cfg, task, seed, current, kept))
                    if _holds_no_device(rig.policy):
                        kept = rig.policy
                    heap.freeze()  # the devices, scene and policy just loaded: out of every full collection
                wd = rig.watchdog
                if rig.world is not None:
                    if wd.level != Level.OK or rig.guard.tripped:
                        # a stop while the new world opened: the simulated operator re-arms
                        # the arm and clears the latch before the episode starts
                        await wd.wait_stopped()
                        await rig.hal.arm.clear_protective_stop()
                        if (wd.level != Level.OK or rig.guard.tripped) and not wd.clear("sim-episode-reset"):
                            raise SetupError("could not clear the safety latch of the new simulated world")
                    rig.world.reset(seed)
                elif wd.level >= Level.STOP:
                    log.error("run.latched", reason="a stop is latched; an operator must clear it before more episodes")
                    break
                evaluator: Evaluator | None = task.evaluator(cfg, rig.world) if rig.world is not None else None
                sink: EpisodeSink = recorder.start_episode(i, {"seed": seed}) if recorder is not None else _NullSink()
                ep = Episode(
                    cfg,
                    rig.hal,
                    rig.clock,
                    rig.policy,
                    rig.perception,
                    rig.guard,
                    rig.watchdog,
                    summary.stats,
                    evaluator=evaluator,
                    sink=sink,
                    index=i,
                    seed=seed,
                    latency=latency,
                    frame_filter=frame_filter,
                    time_limit_s=task.time_limit_s,
                )
                current["ep"] = ep
                result = await ep.run()
                current.pop("ep", None)
                if recorder is not None:
                    recorder.end_episode(i, _result_dict(result))
                summary.results.append(result)
                if on_result is not None:
                    on_result(result)
    finally:
        if recorder is not None:
            recorder.close()
        summary.wall_s = time.perf_counter() - wall0
    return summary


def _result_dict(r: EpisodeResult) -> dict[str, Any]:
    return {
        "index": r.index,
        "seed": r.seed,
        "success": r.success,
        "reason": r.reason,
        "sim_time_s": r.sim_time_s,
        "wall_time_s": r.wall_time_s,
        "level": r.level.name,
        "metrics": r.metrics,
        "events": [
            {
                "t_detect": e.t_detect,
                "t_action": e.t_action,
                "level": e.level.name,
                "source": e.source,
                "reason": e.reason,
            }
            for e in r.events
        ],
    }


def format_result(r: EpisodeResult) -> str:
    status = "SUCCESS" if r.success else "FAILED "
    speed = r.sim_time_s / r.wall_time_s if r.wall_time_s > 0 else float("nan")
    return (
        f"episode {r.index:3d}  seed {r.seed:4d}  {status}  {r.reason}  "
        f"[{r.sim_time_s:5.2f} s sim, {r.wall_time_s:5.2f} s wall, {speed:4.1f}x real time, safety {r.level.name}]"
    )


def run(cfg: Config, console: Any) -> int:
    """Entry point of ``vista-rt run``; returns the process exit code."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vista_rt.evaluation import prepare, results_table

    try:
        prep = prepare(cfg)  # task, variants and disturbance checked; camera disturbances applied
    except ValueError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    try:
        summary = asyncio.run(
            run_episodes(prep.config, on_result=lambda r: console.line(format_result(r)), **prep.run_kwargs)
        )
    except SetupError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    except HalConfigError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    except HalError as exc:
        console.error(f"hardware: {exc}")
        return EXIT_HAL
    ok = sum(r.success for r in summary.results)
    console.line(f"{ok}/{len(summary.results)} episodes succeeded in {summary.wall_s:.1f} s wall time")
    if summary.results:
        console.line(results_table(prep.task, summary.results, prep.variants))
    if summary.recording:
        console.line(f"recording: {summary.recording}")
    console.line("latency (ms):")
    table = summary.stats
    if cfg.runtime.time_mode == "lockstep":
        # virtual time does not move while a stage computes: lateness and capture age are 0 by
        # construction, so show the stages' wall-clock durations only
        table = StageTable(stages=tuple(n for n in table.names() if not n.startswith(("lateness.", "capture"))))
        for n in table.names():
            table.stage(n).add_many(summary.stats.stage(n).samples())
        console.line("(lockstep: wall-clock stage durations; lateness is measured in --realtime runs)")
    console.line(table.format_table())
    summary.stats.log(log)
    return summary.exit_code
