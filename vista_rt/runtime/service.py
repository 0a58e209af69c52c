"""One episode of the control service: the periodic tasks, wired through ring buffers.

Tasks and their phase inside each tick (period ``1 / runtime.rate_hz``)::

    offset 0                   state (arm + gripper)  -> rings.arm, rings.gripper
    offset 0                   camera/<role> (each)    -> rings.cameras[role]
    phases.perception          perception              -> rings.perception   (VDF, E, c_t)
    phases.policy              watchdog                   (staleness, escalation, robot kick)
    phases.policy              policy                  -> current action chunk
    phases.command             command                 -> safety guard -> arm / gripper
    0.95 period                recorder                <- every ring (new entries only)

Every task is a :class:`~vista_rt.runtime.scheduler.PeriodicTask` on the injected clock, so
the same code runs in real time and in lockstep with the simulator. Device calls are bounded
by ``runtime.watchdog.device_timeout_s``; a device that hangs turns into a timeout reported to
the watchdog, which trips the guard and stops the arm in the same call.
"""

from __future__ import annotations

import asyncio
import time
import zlib
from collections.abc import Awaitable, Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
import structlog

from hw.errors import HalConnectionError, HalError, HalTimeoutError, NotApprovedError, ProtectiveStopError
from hw.interfaces import Camera, Hal
from hw.types import ArmState, DeviceFault, GripperState, RGBDFrame, RobotMode, SafetyMode, Waypoint
from vista_rt.config import Config
from vista_rt.evaluation import SIM_DIVERGED
from vista_rt.latency import NO_CALIBRATION, LatencyCalibration
from vista_rt.perception.base import Perception, PerceptionOutput, TrackerStatus
from vista_rt.policy.base import ActionChunk, CameraView, Observation, Policy, policy_camera_roles
from vista_rt.runtime.clock import Clock
from vista_rt.runtime.rings import Rings
from vista_rt.runtime.scheduler import PeriodicTask
from vista_rt.runtime.stats import StageTable
from vista_rt.safety.guard import SafetyGuard
from vista_rt.safety.watchdog import Level, SafetyEvent, Watchdog

log = structlog.get_logger(__name__)

T = TypeVar("T")

LOCKSTEP_WALL_TIMEOUT_S = 2.0
# lockstep: a frame nobody reads within its tick is published just before the next exposure
_NEXT_FRAME = 0.999
# wall-clock bound on one lockstep inference (virtual time holds meanwhile; only a hang reaches it)
LOCKSTEP_INFERENCE_TIMEOUT_S = 30.0
GRIPPER_DEADBAND = 1e-4  # m: smaller increments send no command (the device keeps its goal)
_STATUS_CODE = {s: i for i, s in enumerate(TrackerStatus)}


class FrameFilter(Protocol):
    """Transforms camera frames on their way into the rings (camera-level disturbances)."""

    def reset(self, seed: int) -> None: ...

    def apply(self, role: str, frame: RGBDFrame) -> RGBDFrame: ...


class EpisodeSink(Protocol):
    """Where an episode's records go (the zarr recorder's episode writer)."""

    def append(self, stream: str, t: float, **fields: Any) -> None: ...


class Evaluator(Protocol):
    """Task-specific success detection, fed from the world's ground truth (sim) or operator."""

    def start(self) -> None: ...

    def tick(self, now: float) -> None: ...

    def finish(self, chunk_done: bool, reason: str) -> EpisodeOutcome: ...


@dataclass(slots=True)
class EpisodeOutcome:
    success: bool
    reason: str
    metrics: dict[str, float] = field(default_factory=dict)
    info: dict[str, str] = field(default_factory=dict)  # e.g. {"variant": "cylinder-4cm"}


@dataclass(slots=True)
class EpisodeResult:
    index: int
    seed: int
    success: bool
    reason: str
    sim_time_s: float
    wall_time_s: float
    level: Level
    events: list[SafetyEvent]
    metrics: dict[str, float]
    ticks: int
    late_actions: int
    info: dict[str, str] = field(default_factory=dict)
    starved_ticks: int = 0  # command ticks where the policy's chunk had no action left for the arm
    inferences: int = 0  # calls of a non-inline policy


def gripper_request(chunk: ActionChunk, idx: int, measured_width: float) -> tuple[float, float]:
    """The width to ask the guard for at action ``idx`` and the increment it means: a relative
    action is superposed onto the measured opening, an absolute one (``gripper_targets``) is
    used as it is. Both then pass the guard's clamps (range, increment, energy)."""
    if chunk.gripper_targets is not None:
        target = float(chunk.gripper_targets[idx])
        return target, target - measured_width
    delta = float(chunk.gripper_deltas[idx])
    return measured_width + delta, delta


def frame_digest(frame: RGBDFrame) -> int:
    """Cheap content hash of a strided subsample: equal digests on consecutive frames with new
    timestamps mean a frozen stream."""
    sub = frame.color[::16, ::16]
    return zlib.crc32(np.ascontiguousarray(sub).tobytes()) ^ zlib.crc32(
        np.ascontiguousarray(frame.depth[::16, ::16]).tobytes()
    )


class Episode:
    """Runs one episode against an open HAL."""

    def __init__(
        self,
        cfg: Config,
        hal: Hal,
        clock: Clock,
        policy: Policy,
        perception: Perception,
        guard: SafetyGuard,
        watchdog: Watchdog,
        stats: StageTable,
        evaluator: Evaluator | None = None,
        sink: EpisodeSink | None = None,
        index: int = 0,
        seed: int = 0,
        latency: LatencyCalibration = NO_CALIBRATION,
        frame_filter: FrameFilter | None = None,
        time_limit_s: float = 12.0,
    ) -> None:
        self.cfg = cfg
        self.hal = hal
        self.clock = clock
        self.policy = policy
        self.perception = perception
        self.guard = guard
        self.watchdog = watchdog
        self.stats = stats
        self.evaluator = evaluator
        self.sink = sink
        self.index = index
        self.seed = seed
        self.latency = latency
        self.frame_filter = frame_filter  # camera-level disturbances (occlusion, noise)
        self.time_limit_s = cfg.task.time_limit_s if cfg.task.time_limit_s is not None else time_limit_s
        self.arm_lead = latency.command_lead("arm")
        self.gripper_lead = latency.command_lead("gripper")
        self.period = cfg.runtime.period
        # In lockstep virtual time stands still during a call, so wall-clock timeouts only
        # unblock real hangs and are long; results must not depend on machine load.
        self.device_timeout = (
            max(cfg.runtime.watchdog.device_timeout_s, LOCKSTEP_WALL_TIMEOUT_S)
            if clock.lockstep
            else cfg.runtime.watchdog.device_timeout_s
        )
        self.rings = Rings.create(hal.cameras, cfg.perception.n_points, cfg.runtime.ring_capacity)
        self.chunk: ActionChunk | None = None
        self.chunk_capture_t = float("nan")
        self._last_gripper_action_t = -np.inf
        self._last_safe_pose: np.ndarray | None = None
        self._done = asyncio.Event()
        self._end_reason = ""
        self._chunk_done = False
        self._recorded: dict[str, int] = {}
        self._image_counter: dict[str, int] = {}
        self.late_actions = 0  # actions of arriving chunks whose time had passed (dropped)
        self.starved_ticks = 0  # command ticks where the policy's chunk had no action left for the arm
        self.inferences = 0  # non-inline policy calls
        self._inference_s: list[float] = []  # recent inference durations (wall s), for the lead
        self._inflight: asyncio.Future[ActionChunk] | None = None
        self._inflight_wall_t0 = 0.0
        self._pending: tuple[float, ActionChunk, float] | None = None  # lockstep: (ready_t, chunk, capture_t)
        self._policy_error: BaseException | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._tasks: list[PeriodicTask] = []
        self._t_start = 0.0
        self._trip_t: float | None = None
        self.overruns: dict[str, int] = {}
        self._hung: set[str] = set()  # devices whose call timed out this episode
        self._tracker_status: TrackerStatus | None = None
        mode = cfg.runtime.watchdog.enforce_budgets
        self.enforce_budgets = mode == "always" or (mode == "realtime" and not clock.lockstep)

    # ------------------------------------------------------------------ device calls
    async def _call(self, source: str, coro: Coroutine[Any, Any, T]) -> T | None:
        """Await a device call with the device timeout; report failures to the watchdog.

        A device whose call timed out is treated as hung for the rest of the episode: it is
        not called again (its state goes stale), so one hang costs one timeout, not one per tick.
        """
        if source in self._hung:
            coro.close()
            return None
        try:
            async with asyncio.timeout(self.device_timeout):
                return await coro
        except TimeoutError:
            self._hung.add(source)
            self._report(source, "timeout", f"call did not return within {self.device_timeout:.3f} s")
        except HalTimeoutError as exc:
            self._hung.add(source)
            self._report(source, "timeout", str(exc))
        except ProtectiveStopError as exc:
            self.watchdog.report_fault(source, "protective_stop", str(exc), Level.PROTECTIVE_STOP)
        except HalConnectionError as exc:
            lvl = Level.PROTECTIVE_STOP if source == "arm" else Level.STOP
            self.watchdog.report_fault(source, "disconnected", str(exc), lvl)
        except NotApprovedError as exc:
            self.watchdog.report_fault(source, "not_approved", str(exc), Level.STOP)
        except HalError as exc:
            self.watchdog.report_fault(source, "device_error", str(exc), Level.STOP)
        return None

    def _heartbeat(self, stage: str, duration: float) -> None:
        """Budget check of one stage run; counted always, escalated per ``enforce_budgets``."""
        budget = getattr(self.cfg.runtime.budgets, stage)
        if duration > budget:
            self.overruns[stage] = self.overruns.get(stage, 0) + 1
        if self.enforce_budgets:
            self.watchdog.heartbeat(stage, duration)

    def _report(self, source: str, kind: str, detail: str) -> None:
        self.watchdog.report_fault(source, kind, detail, Level.STOP)

    # ------------------------------------------------------------------ tasks
    async def _state_tick(self, tick: int) -> None:
        t0 = time.perf_counter()
        arm, grip = await asyncio.gather(
            self._call("arm", self.hal.arm.read_state()), self._call("gripper", self.hal.gripper.read_state())
        )
        if arm is not None:
            self._write_arm(arm)
        if grip is not None:
            self._write_gripper(grip)
        self.stats.stage("state").add(time.perf_counter() - t0)

    def _write_arm(self, s: ArmState) -> None:
        t = self.latency.correct_state_time("arm", s.t_host)
        self.rings.arm.write(
            t,
            tcp_pose=s.tcp_pose,
            joints=s.joints,
            tcp_speed=s.tcp_speed,
            tcp_force=s.tcp_force,
            t_controller=s.t_controller,
            safety_mode=int(s.safety_mode),
            program_running=s.program_running,
            connected=s.connected,
        )
        if s.connected:
            # age on the runtime clock; a controller timestamp that stops advancing is a frozen stream
            self.watchdog.input_seen("arm_state", t, hash(s.t_controller))
        if s.safety_mode == SafetyMode.PROTECTIVE_STOP:
            self.watchdog.report_fault("arm", "protective_stop", "arm reports a protective stop", Level.PROTECTIVE_STOP)
        elif not s.safety_mode.allows_motion:
            self.watchdog.report_fault(
                "arm", "safety_mode", f"arm safety mode {s.safety_mode.name}", Level.PROTECTIVE_STOP
            )
        elif not s.program_running:
            self.watchdog.report_fault("arm", "program_stopped", "arm control script not running", Level.STOP)

    def _write_gripper(self, s: GripperState) -> None:
        t = self.latency.correct_state_time("gripper", s.t_host)
        self.rings.gripper.write(t, width=s.width, speed=s.speed, force=s.force, moving=s.moving, fault=int(s.fault))
        self.watchdog.input_seen("gripper_state", t)
        if s.fault != 0:
            self.watchdog.report_fault(
                "gripper", "fault", f"gripper fault {s.fault.name}: {s.fault_detail}", Level.STOP
            )

    @property
    def _perception_reads_frames(self) -> bool:
        """Vision perception reads the wrist frames; the oracle reads the simulator."""
        return self.perception.name != "oracle"

    def _frame_needed_after(self, role: str) -> float:
        """How long after its exposure a frame is first read: by vision perception (the wrist
        view), by the policy (the views it reads), or else by nobody before the next frame."""
        phases = self.cfg.runtime.phases
        if role == "wrist" and self._perception_reads_frames:
            return phases.perception
        roles = policy_camera_roles(self.policy)
        if roles is None or role in roles:
            return phases.policy
        return self.period * _NEXT_FRAME

    def _camera_tick_fn(self, role: str, cam: Camera) -> Callable[[int], Awaitable[None]]:
        ring = self.rings.cameras[role]

        async def tick(k: int) -> None:
            t0 = time.perf_counter()
            # In lockstep the simulated camera exposes now and renders while physics runs on.
            # The frame enters its ring at a fixed virtual time, by the time its first reader
            # runs: whether it was drawn early or late, every run sees the same frames. An
            # episode's first frame is published at once: nothing older is there to stand in.
            publish = self.clock.now() + (self._frame_needed_after(role) if k > 0 else 0.0)
            with self.clock.background(until=publish):
                frame = await self._read_frame(role, cam)
            if frame is None:
                return
            if self.clock.lockstep:
                waited = time.perf_counter()
                await self.clock.sleep_until(publish, priority=-1.0)  # before the readers due then
                t0 += time.perf_counter() - waited  # the stage is the read and the write, not the wait
            if self.frame_filter is not None:
                frame = self.frame_filter.apply(role, frame)
            t_cap = self.latency.correct_capture_time(role, frame.t_host)
            ring.write(t_cap, color=frame.color, depth=frame.depth, seq=frame.seq, t_device=frame.t_device)
            digest = frame_digest(frame)
            self.watchdog.input_seen(f"camera.{role}", t_cap, digest)
            self.stats.stage(f"camera.{role}").add(time.perf_counter() - t0)
            capture = max(0.0, self.clock.now() - t_cap)
            self.stats.stage("capture").add(capture)
            self._heartbeat("camera", capture)

        return tick

    async def _read_frame(self, role: str, cam: Camera) -> RGBDFrame | None:
        try:
            read_timeout = self.device_timeout if self.clock.lockstep else self.period * 2
            async with asyncio.timeout(read_timeout + self.period):
                return await cam.read(timeout=read_timeout)
        except (TimeoutError, HalTimeoutError):
            # No new frame: the watchdog judges the stream by the age of the last frame.
            return None
        except HalError as exc:
            self.watchdog.report_fault(f"camera.{role}", "device_error", str(exc), Level.STOP)
            return None

    async def _perception_tick(self, _: int) -> None:
        t0 = time.perf_counter()
        grip_e = self.rings.gripper.latest()
        if grip_e is None:
            return
        grip = GripperState(
            t_host=grip_e.t,
            t_device=grip_e.t,
            width=float(grip_e["width"]),
            speed=float(grip_e["speed"]),
            force=float(grip_e["force"]),
            moving=bool(grip_e["moving"]),
        )
        frame: RGBDFrame | None = None
        wrist = self.rings.cameras.get("wrist")
        if wrist is not None and self._perception_reads_frames:
            e = wrist.latest()
            if e is not None:
                frame = RGBDFrame(
                    seq=int(e["seq"]),
                    t_host=e.t,
                    t_device=float(e["t_device"]),
                    color=e["color"],
                    depth=e["depth"],
                    serial=self.hal.cameras["wrist"].serial,
                )
        now = self.clock.now()
        out = self.perception.process(frame, grip, now)
        self._write_perception(out)
        dur = time.perf_counter() - t0
        self.stats.stage("perception").add(dur)
        self._heartbeat("perception", dur)

    def _write_perception(self, out: PerceptionOutput) -> None:
        self.rings.perception.write(
            out.t_capture,
            vdf=out.vdf,
            energy=out.energy,
            c_raw=out.c_raw,
            c_t=out.c_t,
            status=_STATUS_CODE[out.status],
            valid=out.valid,
            frame_t=out.t_capture,
        )
        if out.valid:
            self.watchdog.input_seen("perception", out.t_capture)
        if out.status != self._tracker_status:
            # DEGRADED/LOST already gate the deformation features to the neutral embedding;
            # the watchdog records the transition. A tracker that stays invalid goes stale.
            if self._tracker_status is not None:
                self.watchdog.notice("perception", f"tracker {self._tracker_status.value} -> {out.status.value}")
            self._tracker_status = out.status

    def observation(self) -> Observation | None:
        n = self.cfg.policy.n_obs_steps
        arm_b = self.rings.arm.last(n)
        grip_b = self.rings.gripper.last(n)
        per_b = self.rings.perception.last(self.cfg.perception.horizon)
        if len(arm_b) == 0 or len(grip_b) == 0 or len(per_b) == 0:
            return None
        arm = [
            ArmState(
                t_controller=float(arm_b["t_controller"][i]),
                t_host=float(arm_b.t[i]),
                tcp_pose=arm_b["tcp_pose"][i],
                joints=arm_b["joints"][i],
                tcp_speed=arm_b["tcp_speed"][i],
                tcp_force=arm_b["tcp_force"][i],
                safety_mode=SafetyMode(int(arm_b["safety_mode"][i])),
                robot_mode=RobotMode.RUNNING,
                program_running=bool(arm_b["program_running"][i]),
                connected=bool(arm_b["connected"][i]),
            )
            for i in range(len(arm_b))
        ]
        grip = [
            GripperState(
                t_host=float(grip_b.t[i]),
                t_device=float(grip_b.t[i]),
                width=float(grip_b["width"][i]),
                speed=float(grip_b["speed"][i]),
                force=float(grip_b["force"][i]),
                moving=bool(grip_b["moving"][i]),
            )
            for i in range(len(grip_b))
        ]
        statuses = list(TrackerStatus)
        per = [
            PerceptionOutput(
                t_capture=float(per_b.t[i]),
                seq=int(per_b.seq[i]),
                vdf=per_b["vdf"][i],
                energy=float(per_b["energy"][i]),
                c_raw=float(per_b["c_raw"][i]),
                c_t=float(per_b["c_t"][i]),
                status=statuses[int(per_b["status"][i])],
                valid=bool(per_b["valid"][i]),
            )
            for i in range(len(per_b))
        ]
        horizon = self.cfg.perception.horizon
        vdf = per_b["vdf"]
        c = per_b["c_t"]
        if vdf.shape[0] < horizon:  # pad at the start by repeating the oldest frame
            pad = horizon - vdf.shape[0]
            vdf = np.concatenate([np.repeat(vdf[:1], pad, axis=0), vdf])
            c = np.concatenate([np.repeat(c[:1], pad), c])
        views: dict[str, CameraView] = {}
        for role, ring in self.rings.cameras.items():
            e = ring.latest()
            if e is None:
                continue
            cam = self.hal.cameras[role]
            frame = RGBDFrame(
                seq=int(e["seq"]),
                t_host=e.t,
                t_device=float(e["t_device"]),
                color=e["color"],
                depth=e["depth"],
                serial=cam.serial,
            )
            views[role] = CameraView(
                frame=frame, K=cam.intrinsics.matrix(), T_parent_cam=cam.extrinsics.matrix, parent=cam.extrinsics.parent
            )
        return Observation(
            t=self.clock.now(), arm=arm, gripper=grip, perception=per, vdf_window=vdf, c_window=c, cameras=views
        )

    async def _policy_tick(self, _: int) -> None:
        if self._policy_error is not None:
            err, self._policy_error = self._policy_error, None
            raise err
        if self.watchdog.level >= Level.STOP:
            return
        obs = self.observation()
        if obs is None:
            return
        capture_t = max((v.frame.t_host for v in obs.cameras.values()), default=obs.perception[-1].t_capture)
        if self.policy.inline:
            t0 = time.perf_counter()
            try:
                chunk = self.policy.predict(obs)
            except (ValueError, FloatingPointError) as exc:
                self.watchdog.report_reject("policy", f"policy failed: {exc}")
                return
            self._policy_done(time.perf_counter() - t0)
            self._install(chunk, capture_t)
            return
        await self._schedule_inference(obs, capture_t)

    # ------------------------------------------------------------------ non-inline policies
    # The next chunk is computed while the current one executes: an inference starts when none
    # is in flight and the current chunk has at most ``replan_lead`` actions left (automatic:
    # ceil(inference p99 / period) + 1, so that the new chunk arrives before the old one runs
    # out). It runs in a worker thread; meanwhile the command task keeps executing the current
    # chunk. In realtime the chunk is installed as soon as the thread returns, its actions whose
    # time has passed dropped and counted (``late_actions``). In lockstep the policy task waits
    # for the thread, so virtual time holds while it computes (results do not depend on the
    # machine's speed); the chunk is then delivered ``policy.lockstep_latency_s`` of virtual
    # time after its observation (0: at once), which models a given inference latency
    # deterministically.
    def replan_lead(self) -> int:
        """Actions left in the current chunk at which the next inference starts."""
        pc = self.cfg.policy
        if pc.replan_lead is not None:
            return pc.replan_lead
        if self.clock.lockstep:
            latency = pc.lockstep_latency_s
        elif self._inference_s:
            latency = float(np.percentile(np.asarray(self._inference_s), 99))
        else:
            latency = self.cfg.runtime.budgets.policy
        return int(np.ceil(latency / self.period - 1e-9)) + 1

    def actions_left(self, now: float) -> int:
        """Actions of the current chunk due at ``now`` or later."""
        chunk = self.chunk
        if chunk is None:
            return 0
        i = chunk.index_at(now)
        return 0 if i is None else len(chunk) - i

    async def _schedule_inference(self, obs: Observation, capture_t: float) -> None:
        observe = getattr(self.policy, "observe", None)
        if callable(observe):
            try:
                observe(obs)  # the policy keeps its own per-tick history
            except ValueError as exc:
                self.watchdog.report_reject("policy", f"policy failed: {exc}")
                return
        now = self.clock.now()
        self._deliver_pending(now)
        if self._inflight is not None:
            age = time.perf_counter() - self._inflight_wall_t0
            # a hung or far too slow policy: once the arm has nothing left to execute, every
            # tick the inference overruns its budget counts (the watchdog stops after a few)
            if self.actions_left(now) == 0 and age > self.cfg.runtime.budgets.policy:
                self._heartbeat("policy", age)
            return
        if self._pending is not None or self.actions_left(now) > self.replan_lead():
            return
        executor = self._executor
        if executor is None:
            raise RuntimeError("non-inline policy scheduled outside Episode.run")
        self.inferences += 1
        t0 = time.perf_counter()
        fut = asyncio.get_running_loop().run_in_executor(executor, self.policy.predict, obs)
        if self.clock.lockstep:
            try:
                async with asyncio.timeout(LOCKSTEP_INFERENCE_TIMEOUT_S):
                    chunk = await asyncio.shield(fut)
            except TimeoutError:
                self._inflight = fut  # a hung policy: waited for (bounded) at the end of the episode
                self._inflight_wall_t0 = t0
                limit = LOCKSTEP_INFERENCE_TIMEOUT_S
                self._report("policy", "timeout", f"inference did not return within {limit:.0f} s")
                return
            except (ValueError, FloatingPointError) as exc:
                self.watchdog.report_reject("policy", f"policy failed: {exc}")
                return
            self._policy_done(time.perf_counter() - t0)
            ready = obs.t + self.cfg.policy.lockstep_latency_s
            self._pending = (ready, chunk, capture_t)
            self._deliver_pending(self.clock.now())
            return
        self._inflight = fut
        self._inflight_wall_t0 = t0
        fut.add_done_callback(lambda f: self._inference_done(f, t0, capture_t))

    def _inference_done(self, fut: asyncio.Future[ActionChunk], t0: float, capture_t: float) -> None:
        if self._inflight is fut:
            self._inflight = None
        if fut.cancelled() or self._done.is_set():
            return
        exc = fut.exception()
        if isinstance(exc, (ValueError, FloatingPointError)):
            self.watchdog.report_reject("policy", f"policy failed: {exc}")
            return
        if exc is not None:
            self._policy_error = exc  # raised by the next policy tick: the episode ends with it
            return
        self._policy_done(time.perf_counter() - t0)
        if self.watchdog.level < Level.STOP:
            self._install(fut.result(), capture_t)

    def _deliver_pending(self, now: float) -> None:
        if self._pending is not None and now >= self._pending[0] - 1e-9:
            _, chunk, capture_t = self._pending
            self._pending = None
            self._install(chunk, capture_t)

    def _policy_done(self, dur: float) -> None:
        self.stats.stage("policy").add(dur)
        self._heartbeat("policy", dur)
        if not self.policy.inline:
            self._inference_s.append(dur)
            if len(self._inference_s) > 100:
                del self._inference_s[0]

    def _install(self, chunk: ActionChunk, capture_t: float) -> None:
        """Make ``chunk`` current; its actions whose time has passed are dropped and counted."""
        now = self.clock.now()
        k = chunk.index_at(now)
        if k is None:
            self.late_actions += len(chunk)
            log.warning("policy.chunk_late", t0=round(chunk.t0, 4), now=round(now, 4), actions=len(chunk))
            return
        if k > 0:
            self.late_actions += k
            chunk = chunk.drop_before(k)
        self.chunk = chunk
        self.chunk_capture_t = capture_t
        if chunk.done and not self._done.is_set():
            self._chunk_done = True
            self._finish(f"policy finished ({chunk.label})")

    async def _command_tick(self, _: int) -> None:
        level = self.watchdog.level
        if level >= Level.STOP:
            return
        t0 = time.perf_counter()
        now = self.clock.now()
        self._deliver_pending(now)
        arm_e = self.rings.arm.latest()
        grip_e = self.rings.gripper.latest()
        chunk = self.chunk
        if arm_e is None or grip_e is None or chunk is None:
            return
        arm = self._arm_from_entry(arm_e)
        sent_arm = sent_grip = False
        target_pose = np.full(6, np.nan)
        g_target = float("nan")
        delta = 0.0
        # In a hold the last safe target is repeated. A hold caused only by rejected policy
        # commands keeps checking the policy's output: a good command releases the hold, more
        # bad ones escalate to a stop.
        policy_hold = level == Level.HOLD and all(k == "reject:policy" for k in self.watchdog.hold_keys)
        use_policy = level == Level.OK or policy_hold
        hold = self._hold_waypoints(now)
        if use_policy:
            # sent early by the arm's measured command latency, so that motion happens on time
            times = chunk.times() - self.arm_lead
            keep = times > now
            waypoints = tuple(
                Waypoint(t=float(t), pose=p) for t, p in zip(times[keep], chunk.arm_poses[keep], strict=True)
            )
            if not waypoints:
                self.starved_ticks += 1  # the policy left the arm without a due action
        else:
            waypoints = hold
        approved = None
        if waypoints:
            verdict = self.guard.approve_arm(waypoints, arm, now)
            if verdict.approved is not None:
                approved = verdict.approved
                if use_policy:
                    self.watchdog.report_accept("policy")
            else:
                self.watchdog.report_reject("policy" if use_policy else "hold", verdict.reject or "rejected")
                if use_policy and hold and self.watchdog.level == Level.HOLD:
                    approved = self.guard.approve_arm(hold, arm, now).approved
        if approved is not None:
            await self._call("arm", self.hal.arm.servo(approved))
            first = approved.command.waypoints[0].pose
            target_pose = np.asarray(first)
            self._last_safe_pose = np.asarray(first).copy()
            sent_arm = True
            level = self.watchdog.level
        if level == Level.OK:
            idx = chunk.index_at(now + self.gripper_lead)
            if idx is not None:
                t_act = float(chunk.times()[idx])
                if t_act > self._last_gripper_action_t:
                    self._last_gripper_action_t = t_act
                    grip = self._gripper_from_entry(grip_e)
                    request, delta = gripper_request(chunk, idx, grip.width)
                    if abs(delta) >= GRIPPER_DEADBAND:
                        per = self.rings.perception.latest()
                        energy = float(per["energy"]) if per is not None else 0.0
                        gv = self.guard.approve_gripper(
                            request, grip, energy, speed=chunk.gripper_speed, force=chunk.gripper_force
                        )
                        if gv.approved is None:
                            self.watchdog.report_reject("policy", gv.reject or "rejected")
                        else:
                            await self._call("gripper", self.hal.gripper.move(gv.approved))
                            g_target = gv.approved.command.width
                            sent_grip = True
        self.rings.action.write(
            now,
            tcp_target=target_pose,
            gripper_delta=delta,
            gripper_target=g_target,
            sent_arm=sent_arm,
            sent_gripper=sent_grip,
            level=int(level),
            obs_t=now,
            capture_t=self.chunk_capture_t,
        )
        dur = time.perf_counter() - t0
        self.stats.stage("command").add(dur)
        if sent_arm and np.isfinite(self.chunk_capture_t):
            self.stats.stage("capture_to_command").add(max(0.0, self.clock.now() - self.chunk_capture_t))
        self._heartbeat("command", dur)

    async def _close_executor(self) -> None:
        """Let an inference still in flight finish (the policy is reset next episode), then
        release the worker."""
        executor, self._executor = self._executor, None
        if executor is None:
            return
        fut = self._inflight
        if fut is not None and not fut.done():
            try:
                async with asyncio.timeout(max(self.device_timeout, 5.0)):
                    await asyncio.shield(fut)
            except Exception as exc:  # its result no longer matters; a hang is logged
                log.warning("policy.inference_at_end", error=repr(exc))
        self._inflight = None
        self._pending = None
        executor.shutdown(wait=False)
        if self.inferences:
            log.info(
                "policy.schedule",
                inferences=self.inferences,
                late_actions=self.late_actions,
                starved_ticks=self.starved_ticks,
            )

    def _hold_waypoints(self, now: float) -> tuple[Waypoint, ...]:
        if self._last_safe_pose is None:
            return ()
        return (Waypoint(t=now + self.period, pose=self._last_safe_pose),)

    def _arm_from_entry(self, e: Any) -> ArmState:
        return ArmState(
            t_controller=float(e["t_controller"]),
            t_host=e.t,
            tcp_pose=e["tcp_pose"],
            joints=e["joints"],
            tcp_speed=e["tcp_speed"],
            tcp_force=e["tcp_force"],
            safety_mode=SafetyMode(int(e["safety_mode"])),
            robot_mode=RobotMode.RUNNING,
            program_running=bool(e["program_running"]),
            connected=bool(e["connected"]),
        )

    @staticmethod
    def _gripper_from_entry(e: Any) -> GripperState:
        return GripperState(
            t_host=e.t,
            t_device=e.t,
            width=float(e["width"]),
            speed=float(e["speed"]),
            force=float(e["force"]),
            moving=bool(e["moving"]),
        )

    async def _watchdog_tick(self, _: int) -> None:
        await self.watchdog.tick()
        if self.evaluator is not None:
            self.evaluator.tick(self.clock.now())
        if self.watchdog.level < Level.STOP:
            # The robot-side watchdog: if this loop stalls or dies, the controller stops the arm.
            await self._call("arm", self.hal.arm.kick_watchdog())
        now = self.clock.now()
        if self.watchdog.level >= Level.STOP:
            if self._trip_t is None:
                self._trip_t = now
            if now - self._trip_t >= 0.5:
                ev = self.watchdog.last_event
                self._finish(f"safety {self.watchdog.level.name}: {ev.reason if ev else ''}")
        if now - self._t_start >= self.time_limit_s:
            self._finish(f"time limit {self.time_limit_s:.1f} s reached")

    def _recorder_tick(self, _: int) -> None:
        sink = self.sink
        if sink is None:
            return
        for name, ring in self.rings.all().items():
            last = self._recorded.get(name, -1)
            for seq in range(max(last + 1, ring.count - ring.capacity), ring.count):
                e = ring.get(seq)
                if e is None:
                    continue
                if name.startswith("camera/"):
                    role = name.split("/", 1)[1]
                    if role not in self.cfg.recorder.cameras:
                        continue
                    n = self._image_counter.get(name, 0)
                    self._image_counter[name] = n + 1
                    if n % self.cfg.recorder.image_every:
                        continue
                sink.append(name, e.t, **e.values)
            self._recorded[name] = ring.count - 1

    async def _recorder_task(self, tick: int) -> None:
        self._recorder_tick(tick)

    def on_safety_event(self, ev: SafetyEvent) -> None:
        if self.sink is not None:
            self.sink.append(
                "safety",
                ev.t_detect,
                level=int(ev.level),
                t_action=ev.t_action if ev.t_action is not None else float("nan"),
                source=ev.source,
                reason=ev.reason,
            )

    def on_device_fault(self, fault: DeviceFault) -> None:
        self.watchdog.on_device_fault(fault)

    def _finish(self, reason: str) -> None:
        if not self._done.is_set():
            self._end_reason = reason
            self._done.set()
            for t in self._tasks:
                t.stop()

    # ------------------------------------------------------------------ run
    async def run(self) -> EpisodeResult:
        cfg = self.cfg
        p = self.period
        ph = cfg.runtime.phases
        lat = self.stats
        self.policy.reset(self.seed)
        self.perception.reset()
        if self.frame_filter is not None:
            self.frame_filter.reset(self.seed)
        self._t_start = self.clock.now()
        wall0 = time.perf_counter()
        # inputs that never deliver must go stale, not unnoticed
        inputs = ["arm_state", "gripper_state", "perception", *(f"camera.{r}" for r in self.hal.cameras)]
        for name in inputs:
            self.watchdog.expect_input(name, self._t_start)
        if self.evaluator is not None:
            self.evaluator.start()
        # seed the hold target from the measured pose
        arm0 = await self._call("arm", self.hal.arm.read_state())
        if arm0 is not None:
            self._last_safe_pose = np.asarray(arm0.tcp_pose).copy()
        await self._call("arm", self.hal.arm.kick_watchdog())
        mk = PeriodicTask
        tasks = [
            mk("state", p, self._state_tick, self.clock, lat.stage("lateness.state")),
            *[
                mk(
                    f"camera.{role}",
                    p,
                    self._camera_tick_fn(role, cam),
                    self.clock,
                    lat.stage(f"lateness.camera.{role}"),
                    # exposed (and so drawn) in the order their frames are needed
                    priority=self._frame_needed_after(role),
                )
                for role, cam in self.hal.cameras.items()
            ],
            mk(
                "perception",
                p,
                self._perception_tick,
                self.clock,
                lat.stage("lateness.perception"),
                phase=ph.perception,
            ),
            mk(
                "watchdog",
                p,
                self._watchdog_tick,
                self.clock,
                lat.stage("lateness.watchdog"),
                phase=ph.policy,
            ),
            mk("policy", p, self._policy_tick, self.clock, lat.stage("lateness.policy"), phase=ph.policy),
            mk(
                "command",
                p,
                self._command_tick,
                self.clock,
                lat.stage("lateness.command"),
                phase=ph.command,
            ),
            mk("recorder", p, self._recorder_task, self.clock, None, phase=p * 0.95),
        ]
        self._tasks = tasks
        if not self.policy.inline:
            # one worker: inferences run one at a time, in order, off the event loop
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"policy-{self.policy.name}")
        with self.clock.hold():
            running = [asyncio.create_task(t.run(), name=t.name) for t in tasks]
            await asyncio.sleep(0)
        done_wait: asyncio.Task[Any] = asyncio.create_task(self._done.wait())
        try:
            # the episode ends when it is done, or when a task dies (its error is raised here)
            await asyncio.wait([done_wait, *running], return_when=asyncio.FIRST_COMPLETED)
            for r in running:
                if r.done() and not r.cancelled() and (err := r.exception()) is not None:
                    raise err
        finally:
            # every other task is parked in sleep_until: cancelling them ends the tick cleanly
            for r in [*running, done_wait]:
                r.cancel()
            await asyncio.gather(*running, done_wait, return_exceptions=True)
            await self._close_executor()
        self._recorder_tick(-1)
        outcome = (
            self.evaluator.finish(self._chunk_done, self._end_reason)
            if self.evaluator is not None
            else EpisodeOutcome(success=self._chunk_done, reason=self._end_reason)
        )
        if self.watchdog.level >= Level.STOP and outcome.success:
            outcome = EpisodeOutcome(False, f"safety trip: {self._end_reason}", outcome.metrics, outcome.info)
        divergence = getattr(self.hal.extras.get("sim_world"), "divergence", None)
        if divergence is not None:
            # the simulator, not the policy, failed: the episode is reported as invalid
            info = {**outcome.info, SIM_DIVERGED: f"{divergence.time:.3f}"}
            outcome = EpisodeOutcome(False, f"invalid: {divergence.describe()}", outcome.metrics, info)
        return EpisodeResult(
            index=self.index,
            seed=self.seed,
            success=outcome.success,
            reason=outcome.reason,
            sim_time_s=self.clock.now() - self._t_start,
            wall_time_s=time.perf_counter() - wall0,
            level=self.watchdog.level,
            events=list(self.watchdog.events),
            metrics=outcome.metrics,
            ticks=tasks[0].ticks,
            late_actions=self.late_actions,
            info=outcome.info,
            starved_ticks=self.starved_ticks,
            inferences=self.inferences,
        )
