"""Cross-Scale Object Grasping: grasp, lift, transport, place and release objects of many sizes.

Scene: one object on the table at ``(0, -0.30)`` plus uniform position noise (and a yaw for
boxes and the tofu); mass and friction jitter per episode around each variant's nominal
values (:mod:`vista_rt.tasks.objects`). The place target lies ``place_offset`` (12 cm along
+x by default) from where the object starts, marked by a red decal; the card goes from one
slot holder into a second one there.

Variants: ``task.variants`` names catalogue objects (``box-4cm``, ``cylinder-1.5cm``, ``tofu``,
``card``) or ``seen`` / ``unseen``. ``seen`` is the paper's multi-object training set: boxes and
cylinders 1.5, 2, 3, 4 and 6 cm; ``unseen`` is the rest (1 and 5 cm, the tofu and the card).
With no variants selected the task runs the configured ``hal.sim.object`` (a 4 cm box unless
set otherwise), as the foundation's grasp-and-lift scene did.

Disturbance ``knock`` (``task.disturbance: knock``): once per episode, when the held object has
been lifted ``knock_height`` above the table, it is knocked down out of the grasp and falls back
onto the table, a little to the side (:class:`KnockPush`, an open-loop kick). The expert has to
notice and grasp it again. The card is not knocked: it would fall back into its slot leaning,
which the place step (straight down into the target slot) does not correct.

Metrics (per episode; see :data:`METRICS` for the results table):

* ``success`` (SR): at the end the object rests on the table within ``place_tolerance`` of the
  target, upright (tilt below ``tilt_tolerance_deg``), released (no finger touches it) and
  undamaged.
* ``fall_off`` (FR): the object left both fingers while lifted (its base >= 1 cm above its rest
  height), except when the knock disturbance pushed it out.
* ``damage``: the tofu was crushed or the card creased.
* ``regrasps``: grasps (held and lifted 1 cm) after the first one; ``knocks``: knocks applied.
* also ``lift_m`` (highest lift), ``place_error_m``, ``tilt_deg``, ``grip_peak_n`` (peak grip
  force per finger, 20 Hz), ``final_width_m``, and for the tofu / card ``fragile_peak`` (peak
  filtered grip force in N / peak bend in degrees).

Failure reasons, first match wins: ``tofu crushed (grip force 9.1 N > 6 N)``, ``card creased
(bent 5.1 deg > 4.5 deg)``, ``dropped during lift|during transport|while placing``, ``closed to
4.0 cm and lifted empty``, ``never lifted the object (<why the episode ended>)``, ``not
released: the object is still in the fingers``, ``placed 3.1 cm from the target (tolerance
2.5 cm)``, ``object tipped over at the target (tilt 40 deg)``. ``info`` names the variant, its
group (``seen`` / ``unseen`` / ``default``) and the disturbance.

Time limit (unless ``task.time_limit_s`` is set): 14 s, 20 s with the knock; a clean pick and
place takes ~7.5 s.

Everything here reads simulator ground truth: it is evaluation, never an input of the policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from vista_rt.runtime.service import EpisodeOutcome
from vista_rt.tasks import objects as ob
from vista_rt.tasks.base import MetricSpec, TaskEvaluator, resolve_variants

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from hw.sim.scene import SceneElement
    from hw.sim.world import SimWorld
    from vista_rt.config import Config
    from vista_rt.policy.base import Policy

log = structlog.get_logger(__name__)

KNOCK = "knock"
TIME_LIMIT_S = 14.0
TIME_LIMIT_KNOCK_S = 20.0
PICK_XY = (0.0, -0.30)
_FINGER_GROUPS = (1, 2)  # hw.sim.world geom groups of the left and right finger
_LIFTED = 0.01  # m above the rest height: "lifted" (grasp counted, a loss there is a fall)
_KNOCK_GRACE_S = 0.3  # s after a knock ends during which a loss of contact is the knock's doing

METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("success", "SR"),
    MetricSpec("fall_off", "FR"),
    MetricSpec("damage", "damage"),
    MetricSpec("regrasps", "re-grasps", "mean"),
    MetricSpec("lift_m", "lift (m)", "mean"),
    MetricSpec("place_error_m", "place err (m)", "median"),
    MetricSpec("grip_peak_n", "peak grip (N)", "mean"),
)


class GraspOptions(BaseModel):
    """``task.options`` of the grasping task."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    place_offset: tuple[float, float] = (0.12, 0.0)  # m, target relative to the start (x, y)
    position_noise: float = Field(0.02, ge=0.0, le=0.05)  # m, uniform on x and y
    yaw_noise_deg: float = Field(8.0, ge=0.0, le=30.0)  # boxes and tofu
    mass_jitter: float = Field(0.15, ge=0.0, lt=0.5)  # relative, uniform
    friction_jitter: float = Field(0.10, ge=0.0, lt=0.5)
    place_tolerance: float = Field(0.025, gt=0.0)  # m from the target
    tilt_tolerance_deg: float = Field(15.0, gt=0.0, le=90.0)
    tofu_break_force: float = Field(6.0, gt=0.0)  # N per finger
    card_crease_deg: float = Field(4.5, gt=0.0)
    knock_height: float = Field(0.03, gt=0.0)  # m the object is lifted when the knock comes
    knock_side_speed: float = Field(0.15, ge=0.0, le=1.0)  # m/s sideways (random direction)

    @field_validator("place_offset")
    @classmethod
    def _offset(cls, v: tuple[float, float]) -> tuple[float, float]:
        if math.hypot(*v) > 0.2:
            raise ValueError(f"got {list(v)} (expected a target within 0.2 m of the start)")
        return v


def parse_options(raw: dict[str, Any]) -> GraspOptions:
    from vista_rt.configio import ConfigError

    try:
        return GraspOptions.model_validate(raw)
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            key = ".".join(str(p) for p in err.get("loc", ()))
            if err.get("type") == "extra_forbidden":
                lines.append(
                    f"task.options.{key}: unknown key (expected one of: {', '.join(GraspOptions.model_fields)})"
                )
                continue
            msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
            if not msg.startswith("got "):
                msg = f"got {err.get('input')!r} ({msg[:1].lower() + msg[1:]})"
            lines.append(f"task.options.{key}: {msg}")
        raise ConfigError(lines) from None


# --------------------------------------------------------------------------- scene


@dataclass
class _Body:
    """One variant's body in the compiled model."""

    spec: ob.ObjectSpec
    body: int
    tree: list[int]  # the body and its children (the card's strips)
    qadr: int
    dadr: int
    geoms: list[int]
    masses0: np.ndarray  # nominal body masses of the tree
    inertia0: np.ndarray
    friction0: np.ndarray
    park: tuple[float, float, float]
    fragile: ob.FragileModel | None = None


@dataclass
class Placement:
    """This episode's draw (ground truth for the evaluator)."""

    spec: ob.ObjectSpec
    start: np.ndarray  # (3,) body position at rest
    target: np.ndarray  # (2,) x, y
    fragile: ob.FragileModel | None
    body: int
    geoms: frozenset[int]
    dof: int
    mass: float


@dataclass
class KnockPush:
    """The knock: a blow that knocks the held object down out of the fingers.

    The blow is an open-loop kick: the object gets ``KICK`` m/s downward and ``v_side``
    sideways at once, and its contacts with the gripper are suspended (its geoms' ``contype``
    is cleared; it still collides with the table) until it has fallen clear of the fingertips,
    after which they come back. The fingers therefore snap shut on nothing, the way they do
    when a hand strikes an object out of a compliant grasp, without simulating the strike
    itself (which, on a fin-ray chain preloaded around a 1 cm object, jams and ejects it). Runs
    after every physics step while active: a comparison of two heights."""

    body: int
    geoms: list[int]
    contype0: np.ndarray  # the object's contact types, restored when it is clear
    half_height: float
    t_end: float
    active: bool = True
    released_at: float = math.nan

    KICK = 0.3  # m/s downward

    def step(self, world: SimWorld) -> None:
        d = world.data
        top = float(d.xpos[self.body][2]) + self.half_height
        if top < float(d.site_xpos[world.tcp_site][2]) - 0.004 or d.time >= self.t_end:
            world.model.geom_contype[self.geoms] = self.contype0
            self.active = False
            self.released_at = float(d.time)


class GraspScene:
    """The task's scene element: builds the objects, draws and places one per episode, runs
    the fragile-object models and the knock inside the physics step."""

    def __init__(self, cfg: Config, opts: GraspOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        obj = cfg.hal.sim.object
        if cfg.task.variants:
            self.choices = resolve_variants(GraspingTask(), cfg.task.variants)
            self.specs = [ob.CATALOGUE[n] for n in self.choices]
        else:
            self.choices = ["default"]
            self.specs = [ob.default_spec(obj.shape, obj.width, obj.height, obj.mass, obj.friction)]
        self._bodies: list[_Body] = []
        self._holders: list[int] = []  # mocap ids: pick slot, target slot
        self._marker = -1
        self._world: SimWorld | None = None
        self.placement: Placement | None = None
        self.knock: KnockPush | None = None
        self.episode_seed = 0

    # ------------------------------------------------------------------ MJCF
    def element(self) -> SceneElement:
        from hw.sim.scene import SceneElement

        bodies = [ob.object_mjcf(s, i) for i, s in enumerate(self.specs)]
        n = len(self.specs)
        extra = [ob.marker_mjcf("place_target", n)]
        contact: list[str] = []
        sensor: list[str] = []
        for s in self.specs:
            if s.kind == "card":
                extra += [ob.holder_mjcf("card_slot_pick", n + 1), ob.holder_mjcf("card_slot_place", n + 2)]
                contact.append(ob.card_contact_excludes(s))
            if s.kind == "tofu":
                sensor.append(ob.tofu_sensor(s))
        return SceneElement(
            name="grasping",
            worldbody="\n".join(bodies + extra),
            contact="\n".join(contact),
            sensor="\n".join(sensor),
            on_step=self.on_step,
            reset=self.reset,
        )

    def _bind(self, world: SimWorld) -> None:
        m = world.model
        dt = float(m.opt.timestep)
        self._bodies.clear()
        self._holders.clear()
        for i, s in enumerate(self.specs):
            b = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s.body))
            if b < 0:
                raise ValueError(f"the sim scene has no body {s.body!r}; build the world from this task's scene")
            jnt = int(m.body_jntadr[b])
            tree = [bb for bb in range(m.nbody) if int(m.body_rootid[bb]) == b]
            geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in tree]
            fragile: ob.FragileModel | None = None
            if s.kind == "tofu":
                fragile = ob.TofuModel(m, s, self.opts.tofu_break_force, dt)
            elif s.kind == "card":
                fragile = ob.CardModel(m, s, self.opts.card_crease_deg)
            self._bodies.append(
                _Body(
                    spec=s,
                    body=b,
                    tree=tree,
                    qadr=int(m.jnt_qposadr[jnt]),
                    dadr=int(m.jnt_dofadr[jnt]),
                    geoms=geoms,
                    masses0=np.array(m.body_mass[tree]),
                    inertia0=np.array(m.body_inertia[tree]),
                    friction0=np.array(m.geom_friction[geoms, 0]),
                    park=ob.park_position(i),
                    fragile=fragile,
                )
            )
        for name in ("card_slot_pick", "card_slot_place"):
            bid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))
            if bid >= 0:
                self._holders.append(int(m.body_mocapid[bid]))
        mb = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "place_target"))
        self._marker = int(m.body_mocapid[mb]) if mb >= 0 else -1
        self._world = world

    # ------------------------------------------------------------------ hooks
    def _draw_pose(self, spec: ob.ObjectSpec, rng: np.random.Generator) -> tuple[np.ndarray, float, float, float]:
        """(x, y), yaw, mass factor, friction factor of this episode."""
        if spec.name == "default":  # the foundation's configured object: its own position noise only
            cfg_obj = self.cfg.hal.sim.object
            pn = cfg_obj.position_noise
            noise = rng.uniform(-pn, pn, 2) if pn > 0 else np.zeros(2)
            return np.asarray(cfg_obj.position, dtype=np.float64) + noise, 0.0, 1.0, 1.0
        o = self.opts
        xy = np.asarray(PICK_XY, dtype=np.float64)
        if o.position_noise > 0:
            xy = xy + rng.uniform(-o.position_noise, o.position_noise, 2)
        yaw = 0.0
        if spec.kind in ("box", "tofu") and o.yaw_noise_deg > 0:
            yaw = math.radians(float(rng.uniform(-o.yaw_noise_deg, o.yaw_noise_deg)))
        elif spec.kind == "cylinder":
            yaw = float(rng.uniform(-math.pi, math.pi))
        mass_f = float(rng.uniform(1 - o.mass_jitter, 1 + o.mass_jitter)) if o.mass_jitter > 0 else 1.0
        fric_f = float(rng.uniform(1 - o.friction_jitter, 1 + o.friction_jitter)) if o.friction_jitter > 0 else 1.0
        return xy, yaw, mass_f, fric_f

    def reset(self, world: SimWorld, rng: np.random.Generator) -> None:
        if self._world is not world:
            self._bind(world)
        m, d = world.model, world.data
        if self.knock is not None and self.knock.active:
            m.geom_contype[self.knock.geoms] = self.knock.contype0
        self.knock = None
        d.xfrc_applied[:] = 0.0
        active = self._bodies[int(rng.integers(len(self._bodies)))]
        for bd in self._bodies:  # everything parked, weightless, at rest
            d.qpos[bd.qadr : bd.qadr + 3] = bd.park
            d.qpos[bd.qadr + 3 : bd.qadr + 7] = (1.0, 0.0, 0.0, 0.0)
            m.body_gravcomp[bd.tree] = 1.0
        spec = active.spec
        th = self.cfg.hal.sim.table_height
        xy, yaw, mass_f, fric_f = self._draw_pose(spec, rng)
        self.episode_seed = int(rng.integers(2**31))  # for the disturbance's own draws
        m.body_mass[active.tree] = active.masses0 * mass_f
        m.body_inertia[active.tree] = active.inertia0 * mass_f
        m.geom_friction[active.geoms, 0] = active.friction0 * fric_f
        m.body_gravcomp[active.tree] = 0.0
        z = th + spec.height / 2
        d.qpos[active.qadr : active.qadr + 3] = (xy[0], xy[1], z)
        d.qpos[active.qadr + 3 : active.qadr + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        target = xy + np.asarray(self.opts.place_offset)
        if active.fragile is not None:
            active.fragile.reset(m)
        if isinstance(active.fragile, ob.CardModel):
            for q, r in zip(active.fragile.qadr, active.fragile.rest_qpos(), strict=True):
                d.qpos[q] = r
        for k, hid in enumerate(self._holders):
            if spec.kind == "card":
                hxy = xy if k == 0 else target
                d.mocap_pos[hid] = (hxy[0], hxy[1], th)
            else:
                d.mocap_pos[hid] = ob.park_position(len(self.specs) + 1 + k)
        if self._marker >= 0:
            d.mocap_pos[self._marker] = (target[0], target[1], th)
        self.placement = Placement(
            spec=spec,
            start=np.array([xy[0], xy[1], z]),
            target=target,
            fragile=active.fragile,
            body=active.body,
            geoms=frozenset(active.geoms),
            dof=active.dadr,
            mass=float(m.body_mass[active.tree].sum()),
        )
        log.info("grasping.variant", variant=spec.name, x=round(float(xy[0]), 4), y=round(float(xy[1]), 4))

    def on_step(self, world: SimWorld) -> None:
        p = self.placement
        if p is None:
            return
        if p.fragile is not None:
            p.fragile.step(world.model, world.data)
        k = self.knock
        if k is not None and k.active:
            k.step(world)

    def start_knock(self, world: SimWorld, rng: np.random.Generator, duration: float = 0.5) -> KnockPush:
        """Knock the current object out of the grasp (call with ``world.lock`` held)."""
        p = self.placement
        if p is None:
            raise ValueError("no object placed yet: reset the world first")
        m, d = world.model, world.data
        geoms = sorted(p.geoms)
        contype0 = np.array(m.geom_contype[geoms])
        m.geom_contype[geoms] = 0  # gripper geoms have contype 2 / conaffinity 1: no contact now
        side = float(rng.uniform(-math.pi, math.pi))
        v_side = self.opts.knock_side_speed
        d.qvel[p.dof : p.dof + 3] = (v_side * math.cos(side), v_side * math.sin(side), -KnockPush.KICK)
        d.qvel[p.dof + 3 : p.dof + 6] = 0.0
        # the tilt of the body frame does not matter for the clearance test: use the larger half size
        half = 0.5 * max(p.spec.height, p.spec.width, p.spec.depth)
        self.knock = KnockPush(
            body=p.body,
            geoms=geoms,
            contype0=contype0,
            half_height=half,
            t_end=float(d.time) + duration,
        )
        return self.knock


# --------------------------------------------------------------------------- evaluation


def _tilt_deg(quat: np.ndarray) -> float:
    """Angle between the body's z axis and the world's z axis."""
    x, y = float(quat[1]), float(quat[2])
    zz = 1.0 - 2.0 * (x * x + y * y)
    return math.degrees(math.acos(max(-1.0, min(1.0, zz))))


class GraspEvaluator:
    """Watches one episode at the tick rate (20 Hz) from simulator ground truth."""

    def __init__(self, cfg: Config, world: SimWorld, scene: GraspScene) -> None:
        if scene.placement is None:
            raise ValueError("the grasping scene has not been reset: no object placed")
        self.cfg = cfg
        self.world = world
        self.scene = scene
        self.opts = scene.opts
        self.p: Placement = scene.placement
        self.knock_enabled = cfg.task.disturbance == KNOCK
        self._rng = np.random.default_rng(scene.episode_seed)
        self._reset_state()

    def _reset_state(self) -> None:
        self.lifted = False
        self.holding = False
        self.grasps = 0
        self.knocks = 0
        self.fall_off = False
        self.drop_phase = ""
        self.lift_max = 0.0
        self.grip_peak = 0.0
        self.tcp_z_min = math.inf  # the TCP's lowest point (the grasp) and the opening there
        self.width_low = math.nan
        self._lost_ticks = 0
        self._lost_lift = 0.0
        self._armed = True
        self._knock_window_end = -math.inf

    # ------------------------------------------------------------------ ground truth
    def _contacts(self) -> tuple[bool, bool, float, float]:
        """(left touches, right touches, left normal force, right normal force)."""
        d = self.world.data
        n = int(d.ncon)
        if n == 0:
            return False, False, 0.0, 0.0
        geom = np.asarray(d.contact.geom).reshape(n, 2)
        mine = np.isin(geom, list(self.p.geoms))
        rows = mine[:, 0] ^ mine[:, 1]
        if not rows.any():
            return False, False, 0.0, 0.0
        other = np.where(mine[:, 0], geom[:, 1], geom[:, 0])
        grp = self.world.geom_group[other]
        adr = np.asarray(d.contact.efc_address).reshape(n)
        fn = np.where(adr >= 0, d.efc_force[np.maximum(adr, 0)], 0.0)
        out: list[float] = []
        touch: list[bool] = []
        for g in _FINGER_GROUPS:
            sel = rows & (grp == g)
            touch.append(bool(sel.any()))
            out.append(float(fn[sel].sum()))
        return touch[0], touch[1], out[0], out[1]

    def start(self) -> None:
        self._reset_state()

    def tick(self, now: float) -> None:
        w = self.world
        with w.lock:
            d = w.data
            pos = np.array(d.xpos[self.p.body])
            tcp_z = float(d.site_xpos[w.tcp_site][2])
            width = w.gripper_width()
            left, right, fl, fr = self._contacts()
            t = float(d.time)
            lift = float(pos[2] - self.p.start[2])
            held = left and right
            if held:
                self.grip_peak = max(self.grip_peak, 0.5 * (fl + fr))
            self.lift_max = max(self.lift_max, lift)
            if tcp_z <= self.tcp_z_min + 0.003:
                self.tcp_z_min = min(self.tcp_z_min, tcp_z)
                self.width_low = width
            knock = self.scene.knock
            if knock is not None and not knock.active and math.isfinite(knock.released_at):
                self._knock_window_end = max(self._knock_window_end, knock.released_at + _KNOCK_GRACE_S)
            knocking = knock is not None and knock.active
            if not self.holding and lift < 0.5 * _LIFTED:
                self._armed = True  # back on the table: the next lift is a new grasp
            if held and lift > _LIFTED and not self.holding and self._armed:
                self.holding = True
                self._armed = False
                self.grasps += 1
                self.lifted = True
            if self.holding:
                if left or right:
                    self._lost_ticks = 0
                else:
                    # no finger touches it: two ticks of that is a fall (or a release)
                    self._lost_ticks += 1
                    if self._lost_ticks == 1:
                        self._lost_lift = lift
                    if self._lost_ticks >= 2:
                        self._on_lost(self._lost_lift, pos, knocking or t <= self._knock_window_end)
            if (
                self.knock_enabled
                and self.knocks == 0
                and self.holding
                and held
                and self.p.spec.kind != "card"
                and lift >= self.opts.knock_height
            ):
                self.scene.start_knock(w, self._rng)
                self.knocks += 1
                log.info("grasping.knock", t=round(t, 3), lift=round(lift, 4))

    def _on_lost(self, lift: float, pos: np.ndarray, by_knock: bool) -> None:
        self.holding = False
        self._lost_ticks = 0
        if by_knock or lift < _LIFTED:
            return  # knocked out, or set down (a release)
        if not self.fall_off:
            self.fall_off = True
            moved = float(np.hypot(*(pos[:2] - self.p.start[:2])))
            to_target = float(np.hypot(*(pos[:2] - self.p.target)))
            if to_target < 0.03:
                self.drop_phase = "while placing"
            else:
                self.drop_phase = "during lift" if moved < 0.02 else "during transport"
            log.info("grasping.drop", phase=self.drop_phase, lift=round(lift, 4))

    def finish(self, chunk_done: bool, reason: str) -> EpisodeOutcome:
        w = self.world
        with w.lock:
            d = w.data
            pos = np.array(d.xpos[self.p.body])
            quat = np.array(d.xquat[self.p.body])
            vel = float(np.linalg.norm(d.qvel[self.p.dof : self.p.dof + 3]))
            left, right, _, _ = self._contacts()
            width = w.gripper_width()
        tilt = _tilt_deg(quat)
        err = float(np.hypot(*(pos[:2] - self.p.target)))
        rest = abs(float(pos[2] - self.p.start[2])) < 0.01 and vel < 0.05
        released = not (left or right)
        fr = self.p.fragile
        damaged = fr is not None and fr.damaged
        placed = err <= self.opts.place_tolerance and tilt <= self.opts.tilt_tolerance_deg and rest and released
        success = placed and not damaged
        metrics = {
            "success": float(success),
            "fall_off": float(self.fall_off),
            "damage": float(damaged),
            "regrasps": float(max(0, self.grasps - 1)),
            "knocks": float(self.knocks),
            "lift_m": self.lift_max,
            "place_error_m": err,
            "tilt_deg": tilt,
            "grip_peak_n": self.grip_peak,
            "final_width_m": width,
        }
        if fr is not None:
            metrics["fragile_peak"] = float(fr.peak if isinstance(fr, ob.TofuModel) else math.degrees(fr.peak))
        name = self.p.spec.name
        info = {
            "variant": name,
            "group": "default" if name == "default" else ("seen" if name in ob.SEEN else "unseen"),
            "disturbance": self.cfg.task.disturbance or "none",
        }
        after = f" after {self.grasps - 1} re-grasp{'s' if self.grasps != 2 else ''}" if self.grasps > 1 else ""
        if success:
            why = f"placed {err * 100:.1f} cm from the target{after}"
        elif damaged and fr is not None:
            why = fr.describe()
        elif self.fall_off and not placed:
            why = f"dropped {self.drop_phase}"
        elif not self.lifted:
            if self._tcp_rise() > 0.02:
                why = f"closed to {self.width_low * 100:.1f} cm and lifted empty"
            else:
                why = f"never lifted the object ({reason})" if reason else "never lifted the object"
        elif not released:
            why = "not released: the object is still in the fingers"
        elif err > self.opts.place_tolerance:
            why = f"placed {err * 100:.1f} cm from the target (tolerance {self.opts.place_tolerance * 100:g} cm)"
        elif tilt > self.opts.tilt_tolerance_deg:
            why = f"object tipped over at the target (tilt {tilt:.0f} deg)"
        else:
            why = f"object not resting on the table at the end ({reason})"
        return EpisodeOutcome(success, why, metrics, info)

    def _tcp_rise(self) -> float:
        """How far the TCP rose above its lowest point (m)."""
        w = self.world
        with w.lock:
            z = float(w.data.site_xpos[w.tcp_site][2])
        return z - self.tcp_z_min if math.isfinite(self.tcp_z_min) else 0.0


# --------------------------------------------------------------------------- task


class GraspingTask:
    """Cross-Scale Object Grasping (see the module docstring)."""

    name = "grasping"
    metrics = METRICS

    def __init__(self) -> None:
        self._scene: GraspScene | None = None

    @property
    def time_limit_s(self) -> float:
        """~7.5 s for a clean pick and place; room for slip re-grasps, and for a knock's re-grasp."""
        knock = self._scene is not None and self._scene.cfg.task.disturbance == KNOCK
        return TIME_LIMIT_KNOCK_S if knock else TIME_LIMIT_S

    def variant_names(self) -> list[str]:
        return list(ob.VARIANTS)

    def seen_variants(self) -> list[str]:
        return list(ob.SEEN)

    def default_variants(self) -> list[str]:
        return []  # the configured hal.sim.object

    def disturbances(self) -> list[str]:
        return [KNOCK]

    def scene_elements(self, cfg: Config) -> list[Any]:
        self._scene = GraspScene(cfg, parse_options(cfg.task.options))
        return [self._scene.element()]

    def expert(self, cfg: Config, hal: Hal) -> Policy:
        from vista_rt.policy.scripted import scripted_grasp_for

        return scripted_grasp_for(cfg, hal, place_offset=parse_options(cfg.task.options).place_offset)

    def evaluator(self, cfg: Config, world: Any) -> TaskEvaluator:
        if self._scene is None:
            raise ValueError("the grasping evaluator needs the world built from this task's scene_elements(cfg)")
        return GraspEvaluator(cfg, world, self._scene)
