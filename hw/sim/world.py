"""The one simulated world shared by SimArm, SimGripper and the SimCameras.

Time runs in one of two modes:

* **lockstep**: nothing moves until someone calls :meth:`SimWorld.step_until` (the runtime's
  ``LockstepClock`` binds it as its ``advance`` callback), so the clock's ``now()`` equals
  :attr:`SimWorld.time` and a run is deterministic for a given seed;
* **real time**: :meth:`SimWorld.start` runs a physics thread that keeps
  ``time = s0 + (clock.now() - t0) * realtime_factor``, stepping in short batches under
  :attr:`SimWorld.lock` (MuJoCo releases the GIL while it steps).

Inside every physics step the simulated UR controller (:class:`hw.sim.arm.ArmController`)
and gripper firmware (:class:`hw.sim.gripper.GripperController`) run, contact forces on the
gripper are summed (a protective stop trips on them), scheduled faults fire and the scene
elements' ``on_step`` hooks run.

Ground truth (:meth:`edge_ground_truth`, :meth:`tcp_external_force`, object poses) is for
tests, metrics and the explicitly named oracle perception only.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import mujoco
import numpy as np
import numpy.typing as npt
import structlog

from hw.config import HalConfig, SimArmConfig, SimCameraConfig, SimGripperConfig
from hw.errors import HalConfigError, HalError, HalTimeoutError
from hw.registry import BuildContext, Clock
from hw.sim.faults import DeviceWorker, FaultBoard
from hw.sim.scene import SIDES, GripperGeometry, SceneElement, build_mjcf
from hw.types import EdgeGroundTruth, Float32Array, FloatArray, UInt8Array

if TYPE_CHECKING:
    from hw.sim.camera import _FrameRenderer
    from hw.sim.gl import GLView, Int32Array
    from hw.sim.render_process import RenderServer

T = TypeVar("T")
log = structlog.get_logger(__name__)

StepHook = Callable[["SimWorld"], None]
Int8Array = np.ndarray[Any, np.dtype[np.int8]]
IntArray32 = npt.NDArray[np.int32]
# force on the gripper, contact point, group; with detail: own geom, other geom, normal force
_ContactRows = tuple[FloatArray, FloatArray, Int8Array, IntArray32 | None, IntArray32 | None, FloatArray | None]

# geom groups used to classify contacts
_NOT_GRIPPER, _LEFT, _RIGHT, _GRIPPER_OTHER = 0, 1, 2, 3
_REALTIME_BATCH_S = 0.0005  # wall seconds of physics per lock hold in real-time mode


def world_from_context(ctx: BuildContext) -> SimWorld:
    """The shared world of a HAL build (created on first use).

    A task scene puts its :class:`SceneElement` list in ``ctx.shared["sim_elements"]`` before
    :func:`hw.registry.build_hal`, or puts a ready world in ``ctx.shared["sim_world"]``.
    """
    world = ctx.get_or_create(
        "sim_world",
        lambda: SimWorld(ctx.config, ctx.clock, ctx.lockstep, ctx.seed, tuple(ctx.shared.get("sim_elements", ()))),
    )
    if not isinstance(world, SimWorld):
        raise HalConfigError(f"ctx.shared['sim_world'] holds a {type(world).__name__}, not a SimWorld")
    return world


def _mat_to_quat(mat: FloatArray) -> FloatArray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat, dtype=np.float64).reshape(9))
    return q


@dataclass(frozen=True, slots=True)
class GripperContacts:
    """Contacts between the gripper and everything else at one instant, one row each."""

    geom: IntArray32  # (n,) the gripper geom (e.g. ``left_edge_3``)
    other_geom: IntArray32  # (n,) the geom it touches
    group: Int8Array  # (n,) 1 left finger, 2 right finger, 3 another gripper part
    pos: FloatArray  # (n, 3) contact point, world (= base) frame
    force: FloatArray  # (n, 3) N, force ON the gripper, world frame
    normal_force: FloatArray  # (n,) N, >= 0, the normal component

    @staticmethod
    def empty() -> GripperContacts:
        i32 = np.zeros(0, dtype=np.int32)
        return GripperContacts(
            i32, i32.copy(), np.zeros(0, dtype=np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        )

    def __len__(self) -> int:
        return int(self.geom.shape[0])


# MuJoCo's own divergence checks: when one fires inside mj_step it resets the whole state
# (qpos0, time 0) and counts the warning; the step that caused it is lost
_DIVERGENCE_WARNINGS = (
    ("bad qpos", mujoco.mjtWarning.mjWARN_BADQPOS),
    ("bad qvel", mujoco.mjtWarning.mjWARN_BADQVEL),
    ("bad qacc", mujoco.mjtWarning.mjWARN_BADQACC),
)


# A free object faster than this is a contact resolved as an impulse (a deep penetration, e.g.
# fingers closed onto a small box that slipped between them), not physics: nothing in the scenes
# moves faster than ~1 m/s under control, and falling from the 1 m scene height gives 4.4 m/s.
# Checked every RUNAWAY_CHECK_STEPS physics steps (10 ms): a flung object stays fast far longer.
RUNAWAY_SPEED = 10.0  # m/s
RUNAWAY_CHECK_STEPS = 5
RUNAWAY = "runaway object"


@dataclass(frozen=True, slots=True)
class Divergence:
    """The physics blew up: MuJoCo found NaN, Inf or huge values and reset the state, or a free
    object was flung faster than :data:`RUNAWAY_SPEED`."""

    time: float  # sim time of the step that diverged, s
    warning: str  # "bad qpos" / "bad qvel" / "bad qacc" / RUNAWAY
    index: int  # where MuJoCo found it: a qpos address ("bad qpos") or a degree of freedom
    joint: str  # the joint of that index ("" when unnamed)
    speed: float = 0.0  # RUNAWAY: the object's linear speed, m/s

    def describe(self) -> str:
        joint = f" (joint {self.joint!r})" if self.joint else ""
        if self.warning == RUNAWAY:
            return (
                f"simulation diverged at t={self.time:.3f} s: {RUNAWAY}{joint} at {self.speed:.1f} m/s "
                f"(over {RUNAWAY_SPEED:g} m/s: a penetration resolved as an impulse)"
            )
        where = f"{self.warning} at {'qpos' if self.warning == 'bad qpos' else 'DOF'} {self.index}{joint}"
        return f"simulation diverged at t={self.time:.3f} s: {where}; MuJoCo reset the state"


class SimWorld:
    """One MjModel/MjData, its clock coupling, ground truth and fault injection."""

    def __init__(
        self,
        hal_cfg: HalConfig,
        clock: Clock,
        lockstep: bool,
        seed: int = 0,
        elements: Sequence[SceneElement] = (),
    ) -> None:
        from hw.sim.arm import ArmController
        from hw.sim.gripper import GripperController

        if not isinstance(hal_cfg.arm, SimArmConfig) or not isinstance(hal_cfg.gripper, SimGripperConfig):
            raise HalConfigError("SimWorld needs the sim arm and sim gripper backends")
        self.config = hal_cfg
        self.clock = clock
        self.lockstep = bool(lockstep)
        self.seed = int(seed)
        self.elements = tuple(elements)
        self.geometry = GripperGeometry.from_config(hal_cfg.gripper)
        self.xml = build_mjcf(hal_cfg, self.geometry, self.elements)
        try:
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as exc:
            raise HalConfigError(f"the simulated scene does not compile: {exc}") from exc
        self._set_depth_range()
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.rng = np.random.default_rng(self.seed)
        self.faults = FaultBoard()
        self.timestep = float(self.model.opt.timestep)
        self.step_count = 0
        # the first divergence of this episode (None: the physics stayed finite); see _step_once
        self.divergence: Divergence | None = None
        self._hooks: list[StepHook] = [e.on_step for e in self.elements if e.on_step is not None]
        self._reset_listeners: list[Callable[[int | None], None]] = []
        self._texture_versions: dict[int, int] = {}
        self._users: set[int] = set()
        self._closed = False
        self._closing = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0_host = clock.now()
        self._t0_sim = 0.0
        self.realtime_lag = 0.0
        self._render_worker: DeviceWorker | None = None
        self._gl: concurrent.futures.ThreadPoolExecutor | None = None  # the cameras' GL thread
        self._gl_views: list[GLView] = []  # GL views living on it
        self._render_server: RenderServer | None = None  # the cameras' render process
        self._render_server_lock = threading.Lock()
        self._renderers: dict[str, _FrameRenderer] = {}
        self._index_model()
        self.gripper_force_norm = 0.0  # |net contact force| on the gripper, updated every step
        self.arm_ctl = ArmController(self, hal_cfg.arm)
        self.gripper_ctl = GripperController(self, hal_cfg.gripper)
        self.reset(self.seed)
        log.info(
            "sim world created",
            lockstep=self.lockstep,
            seed=self.seed,
            timestep=self.timestep,
            nv=int(self.model.nv),
            elements=[e.name for e in self.elements],
        )

    # ------------------------------------------------------------------ model indexing
    def _set_depth_range(self) -> None:
        """Clip planes covering every camera's [near, far] (each camera masks its own range)."""
        cams = [c for c in (self.config.cameras.global_, self.config.cameras.wrist) if isinstance(c, SimCameraConfig)]
        if not cams:
            return
        extent = float(self.model.stat.extent)
        self.model.vis.map.znear = 0.9 * min(c.near for c in cams) / extent
        self.model.vis.map.zfar = 1.05 * max(c.far for c in cams) / extent

    def _index_model(self) -> None:
        m = self.model

        def body(name: str) -> int:
            bid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))
            if bid < 0:
                raise HalConfigError(f"the sim scene has no body {name!r}")
            return bid

        self.groot_body = body("gripper_root")
        self.mocap_id = int(m.body_mocapid[body("arm_target")])
        self.groot_qpos = int(m.jnt_qposadr[m.body_jntadr[self.groot_body]])
        self.groot_dof = int(m.jnt_dofadr[m.body_jntadr[self.groot_body]])
        n = self.geometry.n_links
        self.link_bodies = {s: np.array([body(f"{s}_link_{k}") for k in range(n)]) for s in SIDES}
        self.tip_sites = {s: int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{s}_tip")) for s in SIDES}
        self.tcp_site = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp"))
        self.slide_qpos = {s: int(m.jnt_qposadr[m.joint(f"{s}_slide").id]) for s in SIDES}
        self.slide_dof = {s: int(m.jnt_dofadr[m.joint(f"{s}_slide").id]) for s in SIDES}
        hinges = [f"{s}_{kind}_{k}" for s in SIDES for kind in ("bend", "twist") for k in range(n)]
        self.hinge_qpos = np.array([m.jnt_qposadr[m.joint(h).id] for h in hinges])
        fingers = {s: body(f"{s}_finger") for s in SIDES}
        group = np.zeros(m.ngeom, dtype=np.int8)
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            if int(m.body_rootid[b]) != self.groot_body:
                continue
            grp = _GRIPPER_OTHER
            while b > 0:
                if b == fingers["left"]:
                    grp = _LEFT
                elif b == fingers["right"]:
                    grp = _RIGHT
                b = int(m.body_parentid[b])
            group[g] = grp
        self.geom_group = group
        self._geom_group_list: list[int] = group.tolist()
        self.gripper_geoms = np.flatnonzero(group > 0)
        self.edge_geoms = {
            s: np.array([int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{s}_edge_{k}")) for k in range(n)])
            for s in SIDES
        }
        # free bodies other than the gripper: the objects whose poses are ground truth
        self.object_bodies: dict[str, int] = {}
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                b = int(m.jnt_bodyid[j])
                if b != self.groot_body:
                    self.object_bodies[str(m.body(b).name)] = b
        # the objects' free joints' linear-velocity DOFs (3 each), for the runaway check
        free = [int(m.jnt_dofadr[m.body_jntadr[b]]) for b in self.object_bodies.values()]
        self._object_lin_dofs = np.array([d + k for d in free for k in range(3)], dtype=np.intp)

    # ------------------------------------------------------------------ time
    @property
    def time(self) -> float:
        return float(self.data.time)

    def host_time_of(self, sim_t: float) -> float:
        """Runtime-clock time at which the world reaches ``sim_t`` (identity in lockstep)."""
        if self.lockstep:
            return sim_t
        factor = self.config.sim.realtime_factor
        return self._t0_host + (sim_t - self._t0_sim) / factor

    def sim_time_of(self, host_t: float) -> float:
        if self.lockstep:
            return host_t
        factor = self.config.sim.realtime_factor
        return self._t0_sim + (host_t - self._t0_host) * factor

    def step_until(self, t: float) -> None:
        """Lockstep: advance physics until sim time >= ``t`` (``t`` on the runtime clock)."""
        if not self.lockstep:
            raise HalError("step_until drives lockstep worlds only; a real-time world runs its own thread")
        self._check_open()
        with self.lock:
            end = float(t) - 1e-9
            while self.data.time < end:
                self._step_once()

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (lockstep and tests)."""
        if not self.lockstep:
            raise HalError("step drives lockstep worlds only; a real-time world runs its own thread")
        self._check_open()
        with self.lock:
            for _ in range(n):
                self._step_once()

    def _step_once(self) -> None:
        self.arm_ctl.before_step()
        self.gripper_ctl.before_step()
        t0 = float(self.data.time)
        mujoco.mj_step(self.model, self.data)
        self.step_count += 1
        if self.data.time < t0:  # MuJoCo reset the state inside the step (it zeroes the time)
            self._on_divergence(t0)
        elif self.divergence is None and self.step_count % RUNAWAY_CHECK_STEPS == 0 and self._object_lin_dofs.size:
            self._check_runaway(t0)
        self.gripper_force_norm = float(np.linalg.norm(self._contact_total()))
        self.arm_ctl.after_step()
        for kind, target in self.faults.due(self.data.time):
            self._apply_fault(kind, target)
        for hook in self._hooks:
            hook(self)

    def _joint_of(self, warning: str, index: int) -> str:
        """The joint that MuJoCo's warning index falls in: a qpos address for "bad qpos", a
        degree of freedom otherwise."""
        m = self.model
        if warning == "bad qpos" and 0 <= index < m.nq:
            j = int(np.searchsorted(m.jnt_qposadr, index, side="right")) - 1
        elif 0 <= index < m.nv:
            j = int(m.dof_jntid[index])
        else:
            return ""
        return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or ""

    def _check_runaway(self, t0: float) -> None:
        """A free object faster than :data:`RUNAWAY_SPEED` is a divergence too (MuJoCo keeps
        its state: nothing to restore)."""
        v = self.data.qvel[self._object_lin_dofs].reshape(-1, 3)
        speed = np.sqrt(np.einsum("ij,ij->i", v, v))
        k = int(np.argmax(speed))
        if speed[k] > RUNAWAY_SPEED:
            dof = int(self._object_lin_dofs[3 * k])
            joint = self._joint_of(RUNAWAY, dof)
            self._diverged(Divergence(time=t0, warning=RUNAWAY, index=dof, joint=joint, speed=float(speed[k])))

    def _on_divergence(self, t0: float) -> None:
        """MuJoCo reset the state inside the last step (a numerical blow-up: penetration, a
        stiff contact): keep sim time continuous and report what diverged."""
        self.data.time = t0 + self.timestep  # mj_resetData zeroed it
        # the reset cleared the warning counters, then counted the one that caused it
        w = self.data.warning
        name, kind = next(((n, k) for n, k in _DIVERGENCE_WARNINGS if int(w[k].number) > 0), _DIVERGENCE_WARNINGS[0])
        index = int(w[kind].lastinfo)
        mujoco.mj_forward(self.model, self.data)
        self._diverged(Divergence(time=t0, warning=name, index=index, joint=self._joint_of(name, index)))

    def _diverged(self, div: Divergence) -> None:
        """Record the episode's first divergence and stop the arm with a latched protective
        stop, as a real controller would on a state it cannot trust. The episode that follows is
        reported as invalid (:attr:`divergence`)."""
        if self.divergence is None:
            self.divergence = div
        log.error(
            "sim physics diverged",
            sim_time=round(div.time, 4),
            warning=div.warning,
            index=div.index,
            joint=div.joint,
            speed=round(div.speed, 2),
        )
        self.arm_ctl.trip_protective_stop(div.describe())

    # ------------------------------------------------------------------ real time
    def start(self) -> None:
        """Real-time mode: run the physics thread (idempotent). Lockstep: no-op."""
        self._check_open()
        if self.lockstep or self._thread is not None:
            return
        with self.lock:
            self._t0_host = self.clock.now()
            self._t0_sim = self.time
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_realtime, name="sim-physics", daemon=True)
        self._thread.start()
        log.info("sim physics thread started", realtime_factor=self.config.sim.realtime_factor)

    def stop(self) -> None:
        """Stop and join the real-time physics thread (idempotent)."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(5.0)
        if thread.is_alive():
            log.warning("sim physics thread did not stop within 5 s")
        self._thread = None

    def _run_realtime(self) -> None:
        factor = self.config.sim.realtime_factor
        dt = self.timestep
        warned = False
        while not self._stop.is_set():
            target = self.sim_time_of(self.clock.now())
            lag = target - self.data.time
            if lag < dt:
                time.sleep(max(0.0002, (dt - lag) / factor))
                continue
            self.realtime_lag = lag
            if lag > 0.2 and not warned:
                warned = True
                log.warning("sim cannot keep up with real time", lag_s=round(lag, 3))
            deadline = time.perf_counter() + _REALTIME_BATCH_S
            try:
                with self.lock:
                    while self.data.time < target and time.perf_counter() < deadline:
                        self._step_once()
            except Exception:
                log.exception("sim physics step failed; the physics thread stops")
                return
            time.sleep(0)  # let a thread waiting on the lock take it

    # ------------------------------------------------------------------ lifecycle
    def _check_open(self) -> None:
        if self._closed:
            raise HalError("the simulated world is closed")

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def closing(self) -> bool:
        """Closed, or being closed (its render process and GL thread may already be gone)."""
        return self._closing or self._closed

    def acquire(self, device: object) -> None:
        """A device opened on this world (real time: the physics thread starts)."""
        self._check_open()
        self._users.add(id(device))
        self.start()

    def release(self, device: object) -> None:
        """A device closed; the world closes with the last one."""
        if id(device) not in self._users:
            return
        self._users.discard(id(device))
        if not self._users:
            self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closing = True
        self.stop()
        if self._render_worker is not None:
            self._render_worker.close()
            self._render_worker = None
        if self._render_server is not None:
            self._render_server.close()
            self._render_server = None
        if self._gl is not None:
            views, self._gl_views = self._gl_views, []
            for view in views:  # cameras not closed yet lose their context with the world
                self._gl.submit(view.close)
            self._gl.shutdown(wait=True)
            self._gl = None
        self.faults.close()
        self._closed = True
        log.info("sim world closed", sim_time=round(self.time, 4), steps=self.step_count)

    def add_step_hook(self, fn: StepHook) -> None:
        """Run ``fn(world)`` after every physics step (with the lock held)."""
        self._hooks.append(fn)

    def add_reset_listener(self, fn: Callable[[int | None], None]) -> None:
        self._reset_listeners.append(fn)

    # ------------------------------------------------------------------ textures
    def mark_texture_dirty(self, texture_id: int) -> None:
        """A scene element changed ``model.tex_data`` of this texture: every camera uploads it
        to its GL context before its next frame (ink on the calligraphy paper)."""
        self._texture_versions[texture_id] = self._texture_versions.get(texture_id, 0) + 1

    @property
    def texture_versions(self) -> dict[int, int]:
        return dict(self._texture_versions)

    # ------------------------------------------------------------------ episode reset
    def reset(self, seed: int | None = None) -> None:
        """Episode reset: arm at home, gripper open, object re-placed (seeded noise), faults
        cleared and the configured ones re-armed. Sim time keeps running forward (a run of
        episodes gives each its own world: ``vista_rt.app.run_episodes``)."""
        self._check_open()
        with self.lock:
            if seed is not None:
                self.rng = np.random.default_rng(seed)
            m, d = self.model, self.data
            t = float(d.time)
            mujoco.mj_resetData(m, d)
            d.time = t
            home_g = self.arm_ctl.home_groot_matrix()
            quat = _mat_to_quat(home_g[:3, :3])
            a = self.groot_qpos
            d.qpos[a : a + 3] = home_g[:3, 3]
            d.qpos[a + 3 : a + 7] = quat
            d.mocap_pos[self.mocap_id] = home_g[:3, 3]
            d.mocap_quat[self.mocap_id] = quat
            self.gripper_ctl.reset_joints()
            if not self.elements:
                self._place_default_object()
            mujoco.mj_forward(m, d)
            self.arm_ctl.reset()
            self.gripper_ctl.reset()
            self.faults.clear()
            self.faults.schedule(self.config.sim.faults, t)
            for e in self.elements:
                if e.reset is not None:
                    e.reset(self, self.rng)
            mujoco.mj_forward(m, d)
            self.gripper_force_norm = 0.0
            self.divergence = None
            for fn in self._reset_listeners:
                fn(seed)
        log.info("sim episode reset", sim_time=round(t, 4), seed=seed)

    def _place_default_object(self) -> None:
        obj = self.config.sim.object
        jid = int(self.model.body_jntadr[self.object_bodies["object"]])
        a = int(self.model.jnt_qposadr[jid])
        noise = self.rng.uniform(-obj.position_noise, obj.position_noise, 2) if obj.position_noise > 0 else np.zeros(2)
        self.data.qpos[a : a + 3] = (
            obj.position[0] + noise[0],
            obj.position[1] + noise[1],
            self.config.sim.table_height + obj.height / 2,
        )
        self.data.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ faults
    def inject(self, kind: str, target: str = "") -> None:
        """Activate a fault now (kinds: see :mod:`hw.sim.faults`)."""
        with self.lock:
            self._apply_fault(kind, target)

    def _apply_fault(self, kind: str, target: str) -> None:
        kind, target = FaultBoard.normalise(kind, target)
        self.faults.activate(kind, target, self.time)
        if kind == "arm_protective_stop":
            self.arm_ctl.trip_protective_stop("injected fault arm_protective_stop")
        elif kind == "arm_disconnect":
            self.arm_ctl.disconnect()
        elif kind == "physics_blowup":
            self.data.qvel[:] = 1e12  # beyond mjMAXVAL (1e10): the next mj_step resets the state

    def clear_faults(self) -> None:
        """Clear every active fault: hung calls return, the arm reconnects, cameras resume.
        A protective stop stays latched until the arm's ``clear_protective_stop``."""
        with self.lock:
            self.faults.clear()
            self.arm_ctl.reconnect()
        log.info("sim faults cleared")

    # ------------------------------------------------------------------ contacts
    def _contact_rows(self) -> tuple[FloatArray, FloatArray, np.ndarray[Any, np.dtype[np.int8]]] | None:
        """Forces ON the gripper (world frame), contact points and the gripper group of each
        contact between a gripper geom and a non-gripper geom."""
        rows = self._contact_select(detail=False)
        return None if rows is None else rows[:3]

    def _contact_select(self, detail: bool) -> _ContactRows | None:
        """:meth:`_contact_rows`, plus with ``detail`` the gripper geom, the other geom and the
        normal force of each row."""
        idx, forces, normals = self._gripper_contact_forces()
        if not idx:
            return None
        d = self.data
        n = int(d.ncon)
        con = d.contact
        sel = np.array(idx)
        f_on_gripper = np.array(forces)
        geoms = np.asarray(con.geom).reshape(n, 2)[sel]
        on2 = self.geom_group[geoms[:, 1]] > 0
        grp = self.geom_group[geoms]
        group = np.where(on2, grp[:, 1], grp[:, 0])
        pos = np.asarray(con.pos).reshape(n, 3)[sel]
        if not detail:
            return f_on_gripper, pos, group, None, None, None
        own = np.where(on2, geoms[:, 1], geoms[:, 0]).astype(np.int32)
        other = np.where(on2, geoms[:, 0], geoms[:, 1]).astype(np.int32)
        return f_on_gripper, pos, group, own, other, np.maximum(np.array(normals), 0.0)

    def _gripper_contact_forces(self) -> tuple[list[int], list[tuple[float, float, float]], list[float]]:
        """Each contact between a gripper geom and a non-gripper geom: its index, the force ON
        the gripper (world frame) and the signed normal force from the solver. A plain loop:
        it runs at every physics step over a handful of contacts, where it beats a dozen small
        numpy calls several times over."""
        d = self.data
        n = int(d.ncon)
        idx: list[int] = []
        forces: list[tuple[float, float, float]] = []
        normals: list[float] = []
        if n == 0:
            return idx, forces, normals
        con = d.contact
        group = self._geom_group_list
        geoms = con.geom.tolist()
        adrs = con.efc_address.tolist()
        dims = con.dim.tolist()
        efc = d.efc_force
        frames: list[list[float]] | None = None
        for i in range(n):
            g1, g2 = geoms[i]
            on1, on2 = group[g1] > 0, group[g2] > 0
            adr = adrs[i]
            if on1 == on2 or adr < 0:
                continue
            if frames is None:
                frames = con.frame.tolist()
            # force on geom2 from geom1 in the contact frame (normal, tangents: elliptic cones),
            # turned to the gripper side
            s = 1.0 if on2 else -1.0
            f_n = float(efc[adr])
            fn = f_n * s
            ft1 = ft2 = 0.0
            if dims[i] >= 3:
                ft1 = float(efc[adr + 1]) * s
                ft2 = float(efc[adr + 2]) * s
            r = frames[i]
            idx.append(i)
            normals.append(f_n)
            forces.append(
                (
                    fn * r[0] + ft1 * r[3] + ft2 * r[6],
                    fn * r[1] + ft1 * r[4] + ft2 * r[7],
                    fn * r[2] + ft1 * r[5] + ft2 * r[8],
                )
            )
        return idx, forces, normals

    def gripper_contacts(self) -> GripperContacts:
        """Every contact between a gripper geom and a non-gripper geom now (world frame): the
        rows the contact forces are summed from, with their geoms and normal forces. Sensors
        built on the finger contacts (:mod:`hw.sim.tactile`) read this."""
        with self.lock:
            rows = self._contact_select(detail=True)
        if rows is None:
            return GripperContacts.empty()
        f, pos, group, own, other, normal = rows
        if own is None or other is None or normal is None:
            return GripperContacts.empty()
        return GripperContacts(
            geom=own, other_geom=other, group=group.astype(np.int8), pos=pos, force=f, normal_force=normal
        )

    def _contact_total(self) -> FloatArray:
        """The net contact force ON the gripper (world frame), at every physics step."""
        fx = fy = fz = 0.0
        for f in self._gripper_contact_forces()[1]:
            fx += f[0]
            fy += f[1]
            fz += f[2]
        return np.array([fx, fy, fz])

    def tcp_external_force(self) -> FloatArray:
        """Net external wrench ON the gripper assembly from contacts with non-gripper bodies:
        ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in the base frame, torque about the TCP."""
        with self.lock:
            rows = self._contact_rows()
            if rows is None:
                return np.zeros(6)
            f, pos, _ = rows
            p_tcp = self.data.site_xpos[self.tcp_site]
            torque = np.cross(pos - p_tcp, f).sum(axis=0)
            return np.concatenate([f.sum(axis=0), torque])

    # ------------------------------------------------------------------ frames
    def T_base_groot(self) -> FloatArray:
        """Measured gripper-root pose in the base frame (4x4)."""
        with self.lock:
            out = np.eye(4)
            out[:3, :3] = self.data.xmat[self.groot_body].reshape(3, 3)
            out[:3, 3] = self.data.xpos[self.groot_body]
            return out

    @property
    def T_tcp_groot(self) -> FloatArray:
        """G in the TCP frame (fixed)."""
        return self.geometry.T_tcp_groot

    def gripper_width(self) -> float:
        d = self.data
        return float(d.qpos[self.slide_qpos["left"]] + d.qpos[self.slide_qpos["right"]])

    def tcp_to_fingertip(self) -> float:
        """Distance (m) along the tool axis from the TCP down to the fingertips' centre: 0, the
        simulated TCP sits between the fingertips (see :attr:`T_tcp_groot`)."""
        return float(self.geometry.finger_length + self.T_tcp_groot[2, 3])

    # ------------------------------------------------------------------ GL thread
    def gl_submit(self, fn: Callable[[], T]) -> concurrent.futures.Future[T]:
        """Queue ``fn`` on the world's GL thread, which does the GL work of every camera in
        submission order (each :class:`hw.sim.gl.GLView` lives there)."""
        if self._gl is None:
            if self._closed:
                raise HalError("the simulated world is closed")
            self._gl = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim-gl")
        try:
            return self._gl.submit(fn)
        except RuntimeError:  # shut down by a concurrent close
            raise HalError("the simulated world is closed") from None

    def render_server(self) -> RenderServer:
        """The world's render process (``hal.sim.renderer: process``), started on first use;
        every camera's view lives in it and frames are drawn in the order they were exposed."""
        from hw.sim.render_process import RenderServer

        with self._render_server_lock:
            self._check_open()
            if self._render_server is None or not self._render_server.alive:
                if self._render_server is not None:
                    self._render_server.close()
                self._render_server = RenderServer(self)
            return self._render_server

    def gl_adopt(self, view: GLView) -> GLView:
        """Register a view made on the GL thread: the world frees it if it closes first."""
        self._gl_views = [v for v in self._gl_views if not v.closed] + [view]
        return view

    def gl_call(self, fn: Callable[[], T], timeout: float = 20.0) -> T:
        """Run ``fn`` on the GL thread and wait for it (blocking: never on the event loop)."""
        try:
            return self.gl_submit(fn).result(timeout)
        except concurrent.futures.TimeoutError:
            raise HalTimeoutError(f"the sim GL thread did not answer within {timeout:.0f} s") from None

    # ------------------------------------------------------------------ direct rendering
    def _camera_config(self, role: str) -> SimCameraConfig:
        cams = {"global": self.config.cameras.global_, "wrist": self.config.cameras.wrist}
        cfg = cams.get(role)
        if not isinstance(cfg, SimCameraConfig):
            raise HalConfigError(f"no simulated {role!r} camera is configured; expected 'global' or 'wrist'")
        return cfg

    def _render_job(self, role: str, segmentation: bool) -> Any:
        from hw.sim.camera import make_renderer

        r = self._renderers.get(role)
        if r is None:
            cfg = self._camera_config(role)
            cam_id = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, role))
            r = self._renderers[role] = make_renderer(self, cam_id, cfg.width, cfg.height)
        with self.lock:
            r.snapshot()
        if segmentation:
            return r.segmentation()
        color, depth = r.render()
        cfg = self._camera_config(role)
        depth[(depth < cfg.near) | (depth > cfg.far)] = 0.0
        return color, depth

    def _close_renderers(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def _submit_render(self, role: str, segmentation: bool, timeout: float) -> Any:
        self._check_open()
        self._camera_config(role)
        if self._render_worker is None:
            self._render_worker = DeviceWorker("render", self.faults, on_stop=self._close_renderers)
        return self._render_worker.submit(lambda: self._render_job(role, segmentation)).result(timeout)

    def render(self, role: str, timeout: float = 10.0) -> tuple[UInt8Array, Float32Array]:
        """Clean (noise-free) colour and depth of a camera now, rendered on the world's own GL
        thread. Blocking: for tools, benchmarks and training data, not for the event loop
        (devices read through :class:`hw.sim.camera.SimCamera`)."""
        out: tuple[UInt8Array, Float32Array] = self._submit_render(role, False, timeout)
        return out

    def render_segmentation(self, role: str, timeout: float = 10.0) -> Int32Array:
        """Geom id per pixel (-1: none) of a camera now (blocking, like :meth:`render`)."""
        out: Int32Array = self._submit_render(role, True, timeout)
        return out

    # ------------------------------------------------------------------ ground truth
    def edge_ground_truth(self) -> EdgeGroundTruth:
        """Inner-edge points (root to tip, n_links + 1 each) of both fingers in G, their
        undeformed counterparts at the current opening, contact forces and object poses."""
        with self.lock:
            d = self.data
            R = d.xmat[self.groot_body].reshape(3, 3)
            o = d.xpos[self.groot_body]
            edges: dict[str, FloatArray] = {}
            rest: dict[str, FloatArray] = {}
            ll = self.geometry.link_length
            ys = np.arange(self.geometry.n_links + 1) * ll
            for s in SIDES:
                pts = np.vstack([d.xpos[self.link_bodies[s]], d.site_xpos[self.tip_sites[s]][None, :]])
                edges[s] = (pts - o) @ R
                q = float(d.qpos[self.slide_qpos[s]])
                x = -q if s == "left" else q
                rest[s] = np.column_stack([np.full_like(ys, x), ys, np.zeros_like(ys)])
            force = {s: np.zeros(3) for s in SIDES}
            in_contact = False
            rows = self._contact_rows()
            if rows is not None:
                f, _, group = rows
                for s, g in (("left", _LEFT), ("right", _RIGHT)):
                    mask = group == g
                    if mask.any():
                        in_contact = True
                        force[s] = f[mask].sum(axis=0) @ R
            poses = {name: np.concatenate([d.xpos[b], d.xquat[b]]) for name, b in self.object_bodies.items()}
            return EdgeGroundTruth(
                t_host=self.clock.now(),
                width=self.gripper_width(),
                left=edges["left"],
                right=edges["right"],
                left_rest=rest["left"],
                right_rest=rest["right"],
                contact_force_left=force["left"],
                contact_force_right=force["right"],
                in_contact=in_contact,
                object_poses=poses,
            )

    def object_pose(self, name: str = "object") -> FloatArray:
        """(7,) position + quaternion (wxyz) of a free body of the scene."""
        b = self.object_bodies.get(name)
        if b is None:
            raise HalConfigError(f"no free body {name!r} in the scene; have {sorted(self.object_bodies)}")
        with self.lock:
            return np.concatenate([self.data.xpos[b], self.data.xquat[b]])
