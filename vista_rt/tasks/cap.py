"""Cap Unscrewing: twist a threaded cap off a bottle that stands free on the table.

Scene (one bottle per cap diameter, built once per run; each episode puts the drawn one on the
table and parks the others out of sight below the floor, weightless and at rest):

* **bottle**: a free body standing on eight small feet on its rim (so it has a ring of table
  contacts: it resists sliding and spinning by friction and tips about its rim). Body radius
  ``D/2 + 8 mm``, 9.5 cm body + 1.2 cm neck, mass ``0.25 kg + 3 kg/m * D``, table friction
  ``bottle_friction`` (default 0.6). It is held only by friction and gravity: a sideways push
  at the cap of 0.4 N (2 cm bottle) to 1.1 N (6 cm) tips it, 1.8-2.5 N at its base slides it,
  and a grip that can carry its weight (3-4 N) lifts it with a cap that is still screwed on.
* **thread**: a light nut body on the neck with a hinge about the bottle axis (``cap*_turn``,
  positive = counter-clockwise seen from above = loosening; the lower limit 0 is "tight"). The
  cap is welded to the nut at a height that :meth:`CapScene.on_step` raises with the turn,
  ``rise = pitch / 2 pi * turn`` (the weld's relative pose), so the cap climbs the thread; a
  real thread is self-locking, so an axial pull does not turn it. The hinge resists with a dry
  friction torque (``frictionloss``): the **breakaway** torque ``breakaway_factor *
  running_torque`` until the thread has broken loose (``BREAKAWAY_ANGLE`` of rotation, a
  state kept by :meth:`CapScene.on_step`), then the **running** torque, growing with the
  thread's area: ``running_torque_6cm * (D / 6 cm)^2`` (default 21 mN m for 6 cm, 2.3 mN m
  for 2 cm; the breakaway torque stays below half the bottle's spin friction on the table).
* **cap**: a free body welded to the nut. When the nut has turned ``required_turns`` (default
  1 turn = 360 degrees: four grips of the expert, whose wrist turns at most 115 degrees per
  grip) the thread disengages: :meth:`CapScene.on_step` switches the weld off and the cap is a
  loose body that comes away with the fingers.

Variants ``cap-2cm`` ... ``cap-6cm``. ``seen`` is the paper's multi-object training set
(2, 3, 4 and 6 cm; 5 cm is unseen). The boundary-scale single-object settings are the named
groups of :data:`VARIANT_GROUPS` (``min-scale``: 2 cm only, ``max-scale``: 6 cm only), from
:meth:`CapUnscrewingTask.variant_groups`.

Metrics (per episode): ``success`` (SR: the cap came off and the bottle was not dislocated),
``dislocated`` (DR: at any time during the episode the bottle was lifted more than
``lift_limit_m``, tipped more than ``tip_limit_deg`` or its base moved more than
``move_limit_m`` on the table), ``rotation_deg`` (thread rotation achieved), and the worst
tilt / displacement / lift seen. Failure reasons read like ``bottle tipped 23 deg``,
``cap slipped: rotated 40 deg of 360 deg`` (the policy finished early),
``time limit 40.0 s reached: cap rotated 300 deg of 360 deg``.

Options (``task.options``, all optional): ``cap_diameter_cm`` (2..6: only that bottle, the
same as ``task.variants: [cap-Ncm]``), ``required_turns``, ``thread_pitch_m``,
``running_torque_6cm``, ``breakaway_factor``, ``bottle_friction``, ``position_noise_m``,
``tip_limit_deg``, ``move_limit_m``, ``lift_limit_m``.

The evaluator reads ground truth (bottle and cap poses, the thread joint); the expert
(:mod:`vista_rt.policy.cap_expert`) never does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from vista_rt.runtime.service import EpisodeOutcome
from vista_rt.tasks.base import MetricSpec, TaskEvaluator, resolve_variants

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from hw.sim.scene import SceneElement
    from hw.sim.world import SimWorld
    from vista_rt.config import Config
    from vista_rt.policy.base import Policy

log = structlog.get_logger(__name__)

DIAMETERS_CM = (2, 3, 4, 5, 6)
VARIANTS = tuple(f"cap-{d}cm" for d in DIAMETERS_CM)
SEEN = ("cap-2cm", "cap-3cm", "cap-4cm", "cap-6cm")  # the paper's multi-object training set
VARIANT_GROUPS: dict[str, tuple[str, ...]] = {
    "multi-object": SEEN,  # seen in multi-object training; cap-5cm is the unseen one
    "min-scale": ("cap-2cm",),  # boundary-scale single-object training on the smallest cap
    "max-scale": ("cap-6cm",),  # ... and on the largest
}

TABLE_XY = (0.0, -0.30)  # nominal bottle position (base frame)
CAP_HEIGHT = 0.024
NECK_HEIGHT = 0.012
BODY_HEIGHT = 0.095
BODY_LIFT = 0.001  # the body cylinder floats 1 mm above the table; the feet carry the bottle
FOOT_RADIUS = 0.0025
N_FEET = 8
BREAKAWAY_ANGLE = 0.03  # rad of thread rotation after which the thread runs on its running torque
# rotational inertia of the thread (kg m^2): with the stiff friction impedance it keeps the
# dry-friction constraint's creep under a sub-breakaway torque to ~1e-3 rad/s
THREAD_ARMATURE = 1e-4
PARK_DEPTH = 2.5
BOTTLE_TURN_LIMIT_DEG = 20.0  # a failed episode whose bottle turned more says so in its reason
HIDDEN_GROUP = 3  # MjvOption shows geom groups 0-2 by default
WELD_RELPOSE_Z = 5  # eq_data of a weld: anchor (3), relpose position (3), quaternion (4), torquescale


class CapOptions(BaseModel):
    """``task.options`` of the cap-unscrewing task."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cap_diameter_cm: int | None = None  # only this bottle (one of DIAMETERS_CM)
    required_turns: float = Field(1.0, gt=0.05, le=4.0)  # thread turns until the cap comes off
    thread_pitch_m: float = Field(0.003, gt=0.0, le=0.01)  # axial travel per turn
    running_torque_6cm: float = Field(0.021, gt=0.0, le=0.5)  # N m for the 6 cm cap; scales with D^2
    breakaway_factor: float = Field(1.8, ge=1.0, le=5.0)  # breakaway torque / running torque
    bottle_friction: float = Field(0.6, gt=0.05, le=2.0)  # bottle feet on the table
    position_noise_m: float = Field(0.01, ge=0.0, le=0.05)  # uniform noise of the bottle's x, y
    tip_limit_deg: float = Field(10.0, gt=0.0, le=90.0)  # DR: tilt beyond this
    move_limit_m: float = Field(0.015, gt=0.0, le=0.2)  # DR: base displacement on the table
    lift_limit_m: float = Field(0.005, gt=0.0, le=0.1)  # DR: base lifted off the table


def parse_options(raw: dict[str, Any]) -> CapOptions:
    """Validate ``task.options``; every problem becomes one ``task.options.KEY: ...`` line."""
    from vista_rt.configio import ConfigError

    lines: list[str] = []
    opts: CapOptions | None = None
    try:
        opts = CapOptions.model_validate(raw)
    except ValidationError as exc:
        keys = ", ".join(CapOptions.model_fields)
        for err in exc.errors(include_url=False):
            key = ".".join(str(p) for p in err.get("loc", ()))
            if err.get("type") == "extra_forbidden":
                lines.append(f"task.options.{key}: unknown key (expected one of: {keys})")
            else:
                msg = str(err.get("msg", "a valid value")).removeprefix("Input should be ")
                lines.append(f"task.options.{key}: got {err.get('input')!r} (expected {msg})")
    if opts is not None and opts.cap_diameter_cm is not None and opts.cap_diameter_cm not in DIAMETERS_CM:
        shown = ", ".join(str(d) for d in DIAMETERS_CM)
        lines.append(f"task.options.cap_diameter_cm: got {opts.cap_diameter_cm} (expected one of {shown} cm)")
    if lines:
        raise ConfigError(lines)
    if opts is None:  # pragma: no cover - validation either succeeds or adds a line
        raise ConfigError(["task.options: invalid"])
    return opts


@dataclass(frozen=True, slots=True)
class CapSpec:
    """Geometry and thread of one bottle variant (metres, kilograms, newton-metres)."""

    variant: str
    diameter: float
    required_rotation: float  # rad
    pitch: float  # m per turn
    running_torque: float
    breakaway_torque: float
    bottle_friction: float

    @property
    def cap_radius(self) -> float:
        return self.diameter / 2

    @property
    def body_radius(self) -> float:
        return self.diameter / 2 + 0.008

    @property
    def foot_ring_radius(self) -> float:
        """Radius of the circle the feet stand on (the edge a tipping bottle pivots about)."""
        return self.body_radius - FOOT_RADIUS - 0.0005

    @property
    def neck_radius(self) -> float:
        return max(self.diameter / 2 - 0.002, 0.006)

    @property
    def bottle_mass(self) -> float:
        return 0.25 + 3.0 * self.diameter

    @property
    def cap_mass(self) -> float:
        return 0.01 + 0.2 * self.diameter

    @property
    def seat_z(self) -> float:
        """Height of the cap's centre above the bottle's base when screwed tight."""
        return BODY_LIFT + BODY_HEIGHT + NECK_HEIGHT + CAP_HEIGHT / 2

    @property
    def top_z(self) -> float:
        return self.seat_z + CAP_HEIGHT / 2

    @property
    def lead(self) -> float:
        """Axial travel per radian of the thread."""
        return self.pitch / (2 * math.pi)

    @staticmethod
    def make(variant: str, opts: CapOptions) -> CapSpec:
        if variant not in VARIANTS:
            raise ValueError(f"unknown cap variant {variant!r}; expected one of: {', '.join(VARIANTS)}")
        d = int(variant.removeprefix("cap-").removesuffix("cm")) / 100.0
        run = opts.running_torque_6cm * (d / 0.06) ** 2
        return CapSpec(
            variant=variant,
            diameter=d,
            required_rotation=2 * math.pi * opts.required_turns,
            pitch=opts.thread_pitch_m,
            running_torque=run,
            breakaway_torque=run * opts.breakaway_factor,
            bottle_friction=opts.bottle_friction,
        )


def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def bottle_mjcf(k: int, spec: CapSpec, park: tuple[float, float, float]) -> tuple[str, str, str]:
    """(worldbody, equality, contact) fragments of bottle ``k`` parked at ``park``."""
    rb, rn, rc = spec.body_radius, spec.neck_radius, spec.cap_radius
    name = f"cap{k}"
    feet = []
    r_feet = spec.foot_ring_radius
    for i in range(N_FEET):
        a = 2 * math.pi * i / N_FEET
        feet.append(
            f'      <geom name="{name}_foot{i}" type="sphere" size="{FOOT_RADIUS}" '
            f'pos="{_f(r_feet * math.cos(a), r_feet * math.sin(a), FOOT_RADIUS)}" mass="0.001" '
            f'friction="{spec.bottle_friction:.6g} 0.002 0.0001" priority="1" group="{HIDDEN_GROUP}"/>'
        )
    foot_xml = "\n".join(feet)
    body_m = spec.bottle_mass - 0.001 * N_FEET - 0.01
    neck_z = BODY_LIFT + BODY_HEIGHT + NECK_HEIGHT / 2
    cap_pos = (park[0], park[1], park[2] + spec.seat_z)
    turn_max = spec.required_rotation + 0.5
    worldbody = f"""
    <body name="{name}_bottle" pos="{_f(*park)}" gravcomp="1">
      <freejoint name="{name}_bottle_free"/>
      <geom name="{name}_body" type="cylinder" size="{_f(rb, BODY_HEIGHT / 2)}"
            pos="{_f(0, 0, BODY_LIFT + BODY_HEIGHT / 2)}" mass="{body_m:.6g}" friction="0.6 0.005 0.0001"
            material="cap_bottle"/>
{foot_xml}
      <geom name="{name}_neck" type="cylinder" size="{_f(rn, NECK_HEIGHT / 2)}" pos="{_f(0, 0, neck_z)}"
            mass="0.01" material="cap_neck"/>
      <body name="{name}_nut" pos="{_f(0, 0, spec.seat_z)}" gravcomp="1">
        <inertial pos="0 0 0" mass="0.002" diaginertia="2e-7 2e-7 2e-7"/>
        <joint name="{name}_turn" type="hinge" axis="0 0 1" range="{_f(0, turn_max)}"
               frictionloss="{spec.breakaway_torque:.6g}" damping="0.0005" armature="{THREAD_ARMATURE:.6g}"
               solreffriction="0.004 1" solimpfriction="0.99 0.999 0.001"/>
      </body>
    </body>
    <body name="{name}_cap" pos="{_f(*cap_pos)}" gravcomp="1">
      <freejoint name="{name}_cap_free"/>
      <geom name="{name}_cap" type="cylinder" size="{_f(rc, CAP_HEIGHT / 2)}" mass="{spec.cap_mass:.6g}"
            friction="1.0 0.005 0.0001" condim="4" material="cap_cap"/>
      <geom name="{name}_cap_mark" type="box" size="{_f(rc * 0.45, 0.0015, 0.0005)}"
            pos="{_f(rc * 0.45, 0, CAP_HEIGHT / 2)}" mass="0.0001" contype="0" conaffinity="0" material="cap_mark"/>
    </body>"""
    equality = (
        f'    <weld name="{name}_weld" body1="{name}_nut" body2="{name}_cap" relpose="0 0 0 1 0 0 0" '
        f'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
    )
    contact = f'    <exclude body1="{name}_bottle" body2="{name}_cap"/>'
    return worldbody, equality, contact


ASSETS = """
    <material name="cap_bottle" rgba="0.35 0.55 0.85 1"/>
    <material name="cap_neck" rgba="0.85 0.85 0.9 1"/>
    <material name="cap_cap" rgba="0.85 0.2 0.15 1"/>
    <material name="cap_mark" rgba="1 1 1 1"/>"""


@dataclass(slots=True)
class _Bottle:
    """Model indices of one bottle variant (resolved once the model is compiled)."""

    spec: CapSpec
    park: tuple[float, float, float]
    bottle_body: int = -1
    cap_body: int = -1
    nut_body: int = -1
    bottle_qpos: int = -1
    bottle_dof: int = -1
    cap_qpos: int = -1
    cap_dof: int = -1
    turn_qpos: int = -1
    turn_dof: int = -1
    weld: int = -1
    geoms: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass(slots=True)
class EpisodeState:
    """What this episode's scene is (set at reset, updated by ``on_step``)."""

    variant: str = ""
    start_xy: tuple[float, float] = (0.0, 0.0)
    start_z: float = 0.0
    start_yaw: float = 0.0
    broken_loose: bool = False
    detached: bool = False
    detach_time: float = math.nan


class CapScene:
    """The bottles, their reset and the thread's breakaway/disengagement logic."""

    def __init__(self, variants: list[str], opts: CapOptions, table_z: float) -> None:
        self.opts = opts
        self.variants = list(variants)
        self.table_z = float(table_z)
        self.bottles: dict[str, _Bottle] = {}
        for k, v in enumerate(self.variants):
            park = (-1.0 + 0.4 * k, 0.5, self.table_z - PARK_DEPTH)
            self.bottles[v] = _Bottle(CapSpec.make(v, opts), park)
        self.active: _Bottle | None = None
        self.state = EpisodeState()
        self._indexed = False
        # hot-path copies for on_step (plain ints/floats: a few attribute reads per step)
        self._turn_qpos = -1
        self._turn_dof = -1
        self._weld = -1
        self._lead = 0.0
        self._required = math.inf
        self._qpos = self._eq_active = self._eq_data = self._frictionloss = np.zeros(0)
        self._running = 0.0

    # ------------------------------------------------------------------ MJCF
    def element(self) -> SceneElement:
        from hw.sim.scene import SceneElement

        bodies, eqs, contacts = [], [], []
        for k, v in enumerate(self.variants):
            b = self.bottles[v]
            wb, eq, ct = bottle_mjcf(k, b.spec, b.park)
            bodies.append(wb)
            eqs.append(eq)
            contacts.append(ct)
        return SceneElement(
            name="cap-unscrewing",
            assets=ASSETS,
            worldbody="\n".join(bodies),
            equality="\n".join(eqs),
            contact="\n".join(contacts),
            on_step=self.on_step,
            reset=self.reset,
        )

    def _index(self, world: SimWorld) -> None:
        m = world.model

        def oid(kind: mujoco.mjtObj, name: str) -> int:
            i = int(mujoco.mj_name2id(m, kind, name))
            if i < 0:
                raise ValueError(f"the cap scene's model has no {kind.name} {name!r}")
            return i

        for k, v in enumerate(self.variants):
            b = self.bottles[v]
            name = f"cap{k}"
            b.bottle_body = oid(mujoco.mjtObj.mjOBJ_BODY, f"{name}_bottle")
            b.cap_body = oid(mujoco.mjtObj.mjOBJ_BODY, f"{name}_cap")
            b.nut_body = oid(mujoco.mjtObj.mjOBJ_BODY, f"{name}_nut")
            for attr, jname in (
                ("bottle", f"{name}_bottle_free"),
                ("cap", f"{name}_cap_free"),
                ("turn", f"{name}_turn"),
            ):
                j = oid(mujoco.mjtObj.mjOBJ_JOINT, jname)
                setattr(b, f"{attr}_qpos", int(m.jnt_qposadr[j]))
                setattr(b, f"{attr}_dof", int(m.jnt_dofadr[j]))
            roots = {b.bottle_body, b.cap_body}
            # the feet are contact points only: never drawn (group HIDDEN_GROUP in the MJCF)
            b.geoms = np.array(
                [
                    g
                    for g in range(m.ngeom)
                    if int(m.body_rootid[m.geom_bodyid[g]]) in roots and "_foot" not in str(m.geom(g).name)
                ]
            )
            b.weld = oid(mujoco.mjtObj.mjOBJ_EQUALITY, f"{name}_weld")
        self._indexed = True

    # ------------------------------------------------------------------ hooks
    def reset(self, world: SimWorld, rng: np.random.Generator) -> None:
        """Draw this episode's variant and pose; park every other bottle."""
        if not self._indexed:
            self._index(world)
        variant = self.variants[int(rng.integers(len(self.variants)))]
        noise = self.opts.position_noise_m
        dx, dy = rng.uniform(-noise, noise, 2) if noise > 0 else (0.0, 0.0)
        yaw = float(rng.uniform(-math.pi, math.pi))
        self.place(world, variant, (TABLE_XY[0] + float(dx), TABLE_XY[1] + float(dy)), yaw)

    def place(self, world: SimWorld, variant: str, xy: tuple[float, float], yaw: float = 0.0) -> None:
        """Stand bottle ``variant`` tight-capped at ``xy`` on the table (tests call this too)."""
        if not self._indexed:
            self._index(world)
        if variant not in self.bottles:
            raise ValueError(f"variant {variant!r} is not in this scene; it has {', '.join(self.variants)}")
        m, d = world.model, world.data
        for v, b in self.bottles.items():
            on_table = v == variant
            pos = (xy[0], xy[1], self.table_z) if on_table else b.park
            quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)) if on_table else (1.0, 0.0, 0.0, 0.0)
            d.qpos[b.bottle_qpos : b.bottle_qpos + 3] = pos
            d.qpos[b.bottle_qpos + 3 : b.bottle_qpos + 7] = quat
            d.qpos[b.cap_qpos : b.cap_qpos + 3] = (pos[0], pos[1], pos[2] + b.spec.seat_z)
            d.qpos[b.cap_qpos + 3 : b.cap_qpos + 7] = quat
            d.qvel[b.bottle_dof : b.bottle_dof + 6] = 0.0
            d.qvel[b.cap_dof : b.cap_dof + 6] = 0.0
            d.qpos[b.turn_qpos] = 0.0
            d.qvel[b.turn_dof] = 0.0
            g = 0.0 if on_table else 1.0
            m.body_gravcomp[b.bottle_body] = g
            m.body_gravcomp[b.cap_body] = g
            m.dof_frictionloss[b.turn_dof] = b.spec.breakaway_torque if on_table else 0.0
            # geom group 3 is not drawn by the cameras: parked bottles cost no rendering
            m.geom_group[b.geoms] = 0 if on_table else HIDDEN_GROUP
            # parked bottles carry no constraints (they rest weightless, out of sight)
            d.eq_active[b.weld] = int(on_table)
            m.eq_data[b.weld, WELD_RELPOSE_Z] = 0.0
        b = self.bottles[variant]
        self.active = b
        self._turn_qpos, self._turn_dof, self._weld = b.turn_qpos, b.turn_dof, b.weld
        self._lead = b.spec.lead
        self._qpos, self._eq_active = d.qpos, d.eq_active
        self._eq_data, self._frictionloss = m.eq_data, m.dof_frictionloss
        self._required = b.spec.required_rotation
        self._running = b.spec.running_torque
        self.state = EpisodeState(
            variant=variant, start_xy=(float(xy[0]), float(xy[1])), start_z=self.table_z, start_yaw=float(yaw)
        )
        mujoco.mj_forward(m, d)
        log.info("cap.reset", variant=variant, x=round(xy[0], 4), y=round(xy[1], 4))

    def on_step(self, world: SimWorld) -> None:
        """Thread state machine, after every physics step (a few scalar reads and writes on
        array views cached at :meth:`place`)."""
        st = self.state
        if st.detached or self._turn_qpos < 0:
            return
        q = float(self._qpos[self._turn_qpos])
        # the thread: the cap sits higher on the nut by the lead per radian turned
        self._eq_data[self._weld, WELD_RELPOSE_Z] = self._lead * q
        if not st.broken_loose and q > BREAKAWAY_ANGLE:
            st.broken_loose = True
            self._frictionloss[self._turn_dof] = self._running
        if q >= self._required:
            st.detached = True
            st.detach_time = float(world.data.time)
            self._eq_active[self._weld] = 0

    # ------------------------------------------------------------------ ground truth (evaluator, tests)
    def require_active(self) -> _Bottle:
        if self.active is None:
            raise ValueError("the cap scene has no bottle on the table yet (the world was not reset)")
        return self.active

    def thread_angle(self, world: SimWorld) -> float:
        return float(world.data.qpos[self.require_active().turn_qpos])

    def bottle_pose(self, world: SimWorld) -> tuple[np.ndarray, np.ndarray]:
        b = self.require_active()
        return world.data.xpos[b.bottle_body].copy(), world.data.xmat[b.bottle_body].reshape(3, 3).copy()

    def cap_position(self, world: SimWorld) -> np.ndarray:
        out: np.ndarray = world.data.xpos[self.require_active().cap_body].copy()
        return out


@dataclass(slots=True)
class Dislocation:
    tilt_deg: float = 0.0
    moved_m: float = 0.0
    lift_m: float = 0.0
    turn_deg: float = 0.0  # bottle yaw about its axis (a turn with the cap; not a dislocation)


def measure_bottle(scene: CapScene, world: SimWorld) -> Dislocation:
    """Tilt of the bottle axis from vertical, base displacement on the table, base lift."""
    pos, R = scene.bottle_pose(world)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(R[2, 2])))))
    sx, sy = scene.state.start_xy
    moved = math.hypot(float(pos[0]) - sx, float(pos[1]) - sy)
    # the lowest foot: a tipped bottle stands on its rim of feet, it is not lifted
    ring = scene.require_active().spec.foot_ring_radius
    z_axis = R[:, 2]
    horiz = math.hypot(float(z_axis[0]), float(z_axis[1]))
    lift = float(pos[2]) - ring * horiz - scene.state.start_z
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    turn = abs(math.degrees(math.remainder(yaw - scene.state.start_yaw, 2 * math.pi)))
    return Dislocation(tilt, moved, max(0.0, lift), turn)


class CapEvaluator:
    """SR/DR from ground truth, tracked every tick: the first kind of dislocation seen names the
    failure, with the worst value of that kind over the episode (a bottle that tipped and
    rocked back still counts)."""

    def __init__(self, scene: CapScene, world: SimWorld, opts: CapOptions) -> None:
        self.scene = scene
        self.world = world
        self.opts = opts
        self.worst = Dislocation()
        self.first_kind = ""  # "lifted", "tipped" or "moved"

    def start(self) -> None:
        self.worst = Dislocation()
        self.first_kind = ""
        self.tick(0.0)

    def tick(self, now: float) -> None:
        with self.world.lock:
            m = measure_bottle(self.scene, self.world)
        w = self.worst
        w.tilt_deg = max(w.tilt_deg, m.tilt_deg)
        w.moved_m = max(w.moved_m, m.moved_m)
        w.lift_m = max(w.lift_m, m.lift_m)
        w.turn_deg = max(w.turn_deg, m.turn_deg)
        if not self.first_kind:
            o = self.opts
            if m.lift_m > o.lift_limit_m:
                self.first_kind = "lifted"
            elif m.tilt_deg > o.tip_limit_deg:
                self.first_kind = "tipped"
            elif m.moved_m > o.move_limit_m:
                self.first_kind = "moved"

    @property
    def dislocation_reason(self) -> str:
        w = self.worst
        if self.first_kind == "lifted":
            return f"bottle lifted {w.lift_m * 100:.1f} cm off the table"
        if self.first_kind == "tipped":
            return f"bottle tipped {w.tilt_deg:.0f} deg"
        if self.first_kind == "moved":
            return f"bottle moved {w.moved_m * 100:.1f} cm"
        return ""

    def finish(self, chunk_done: bool, reason: str) -> EpisodeOutcome:
        self.tick(math.nan)
        with self.world.lock:
            angle = self.scene.thread_angle(self.world)
            cap = self.scene.cap_position(self.world)
            bottle, _ = self.scene.bottle_pose(self.world)
        st = self.scene.state
        spec = self.scene.require_active().spec
        required_deg = math.degrees(spec.required_rotation)
        rot_deg = math.degrees(angle)
        cap_above_seat = float(cap[2] - (bottle[2] + spec.seat_z))
        dislocated = bool(self.first_kind)
        w = self.worst
        metrics = {
            "success": 0.0,
            "dislocated": float(dislocated),
            "rotation_deg": rot_deg,
            "rotation_frac": min(1.0, angle / spec.required_rotation),
            "unscrewed": float(st.detached),
            "tilt_deg": w.tilt_deg,
            "moved_m": w.moved_m,
            "lift_m": w.lift_m,
            "bottle_turn_deg": w.turn_deg,
            "cap_lift_m": cap_above_seat,
        }
        info = {"variant": st.variant, "diameter_cm": f"{spec.diameter * 100:.0f}"}
        if dislocated:
            return EpisodeOutcome(False, self.dislocation_reason, metrics, info)
        if st.detached:
            metrics["success"] = 1.0
            return EpisodeOutcome(True, detached_reason(rot_deg, cap_above_seat), metrics, info)
        progress = f"rotated {rot_deg:.0f} deg of {required_deg:.0f} deg"
        if not chunk_done:
            return EpisodeOutcome(False, f"{reason}: cap {progress}", metrics, info)
        if w.turn_deg > BOTTLE_TURN_LIMIT_DEG:
            return EpisodeOutcome(False, f"bottle turned {w.turn_deg:.0f} deg with the cap: {progress}", metrics, info)
        if not st.broken_loose:
            return EpisodeOutcome(False, f"cap never broke loose: {progress}", metrics, info)
        return EpisodeOutcome(False, f"cap slipped: {progress}", metrics, info)


def detached_reason(rot_deg: float, cap_above_seat_m: float) -> str:
    """The outcome text of a success: how far the cap turned and where it ended, above its seat
    (still held, lifted clear of the neck) or below it (let go off the thread and fallen)."""
    if cap_above_seat_m >= 0.0:
        return f"cap unscrewed ({rot_deg:.0f} deg) and lifted {cap_above_seat_m * 100:.1f} cm"
    return f"cap unscrewed ({rot_deg:.0f} deg) and dropped {-cap_above_seat_m * 100:.1f} cm below its seat"


class CapUnscrewingTask:
    """Unscrew the cap of a free-standing bottle (see the module docstring)."""

    name = "cap-unscrewing"
    time_limit_s = 40.0  # four grip-twist-release cycles take ~27 s of episode time
    metrics: Sequence[MetricSpec] = (
        MetricSpec("success", "SR"),
        MetricSpec("dislocated", "DR"),
        MetricSpec("rotation_deg", "rotation (deg)", "mean"),
        MetricSpec("tilt_deg", "max tilt (deg)", "mean"),
    )

    def __init__(self) -> None:
        self.scene: CapScene | None = None

    def variant_names(self) -> list[str]:
        return list(VARIANTS)

    def seen_variants(self) -> list[str]:
        return list(SEEN)

    def default_variants(self) -> list[str]:
        return self.seen_variants()

    @staticmethod
    def variant_groups() -> dict[str, tuple[str, ...]]:
        """Named training sets of the paper (multi-object, and the two boundary scales)."""
        return dict(VARIANT_GROUPS)

    def disturbances(self) -> list[str]:
        return []

    def options(self, cfg: Config) -> CapOptions:
        return parse_options(cfg.task.options)

    def episode_variants(self, cfg: Config) -> list[str]:
        """The variants episodes draw from: ``task.variants`` (seen/unseen/names), or the one
        bottle of ``task.options.cap_diameter_cm``."""
        from vista_rt.configio import ConfigError

        opts = self.options(cfg)
        if opts.cap_diameter_cm is None:
            return resolve_variants(self, cfg.task.variants)
        only = f"cap-{opts.cap_diameter_cm}cm"
        if cfg.task.variants and only not in resolve_variants(self, cfg.task.variants):
            chosen = list(cfg.task.variants)
            raise ConfigError([f"task.options.cap_diameter_cm: {only} is not in task.variants {chosen}"])
        return [only]

    def scene_elements(self, cfg: Config) -> list[Any]:
        opts = self.options(cfg)
        variants = self.episode_variants(cfg)
        self.scene = CapScene(variants, opts, cfg.hal.sim.table_height)
        return [self.scene.element()]

    def expert(self, cfg: Config, hal: Hal) -> Policy:
        from vista_rt.policy.cap_expert import cap_expert_for

        return cap_expert_for(cfg, hal)

    def evaluator(self, cfg: Config, world: Any) -> TaskEvaluator:
        if self.scene is None:
            raise ValueError("the cap-unscrewing evaluator needs the task's scene: call scene_elements(cfg) first")
        return CapEvaluator(self.scene, world, self.options(cfg))
