"""The Cross-Scale Object Grasping catalogue: object specs, their MJCF, and the fragile-object models.

Variants (``task.variants``): boxes and cylinders 1, 1.5, 2, 3, 4, 5 and 6 cm across the grasp,
each with its own mass and friction, a fragile ``tofu`` block and a playing ``card``.

* Boxes are square in plan (``width`` x ``width``), cylinders stand on their base; 5 cm tall
  below 2 cm, 6 cm tall from 2 cm on. Mass grows with size and friction falls with it
  (``_solid``): ``box-6cm`` weighs 0.2 kg at friction 0.45, so at the expert's gentle first
  grip (~3 N per finger) the big ones and the tofu sometimes slip, and the expert has to
  notice and grip harder. ``box-4cm`` is the foundation's default object (0.05 kg, 0.9).
* ``tofu``: 5 x 5 x 4 cm, 0.12 kg, wet (friction 0.3). A touch sensor over its side faces
  measures the normal force of the finger contacts (MuJoCo sums it from the contact forces,
  as ``mj_contactForce`` does); the grip force is half the sum (one finger's share), low-pass
  filtered over ``TOFU_FILTER_S`` so that a one-step spike does not count. Above the break
  force (6 N by default) the block is crushed: damage, latched, and it turns brown. Held too
  gently it slides out of the fingers.
* ``card``: a 63 x 88 mm playing card, 0.5 mm thick, standing in a slot holder with its face
  toward the global camera; it goes into a second holder at the place target. The fingers
  pinch it by its two vertical edges, so the squeeze loads the card in its own plane. It is
  three strips (21 mm each) joined by two stiff hinges about the vertical; a small built-in bow
  (``CARD_BOW_RAD``) makes it bend out of plane under the squeeze: ~1 deg beyond its rest
  shape at 2.4 N, ~4 deg at 4.3 N, ~6 deg at 14 N. When a hinge bends more than the crease
  angle (4.5 deg by default, i.e. a squeeze of ~5 N) the card is creased: damage, latched, and
  the crease stays (the hinge's rest angle moves to the bent one).

Objects have contact priority over the fingers and the table, so their friction (not the
finger pads') applies, and a contact impedance (``CONTACT_SOLIMP``) that lets a held object
creep less under MuJoCo's soft friction.

Every variant's body is built once per run (only those the run may draw) and parked below the
floor, weightless, while another variant is on the table. The body and geom of variant ``v``
are named ``object_<v>``; the plain configured object (no variants selected) keeps the
foundation's names ``object`` / material ``object``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import mujoco
import numpy as np

Kind = Literal["box", "cylinder", "tofu", "card"]

WIDTHS_CM: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0)
SEEN_WIDTHS_CM: tuple[float, ...] = (1.5, 2.0, 3.0, 4.0, 6.0)  # the paper's multi-object training set

TOFU_FILTER_S = 0.02  # s, time constant of the tofu's grip-force filter
CARD_STRIPS = 3
CARD_THICKNESS = 0.0005
CARD_WIDTH = 0.063  # across the grasp (x)
CARD_HEIGHT = 0.088
CARD_MASS = 0.0018
CARD_HINGE_STIFFNESS = 0.12  # N·m/rad per hinge (ideal buckling load stiffness / strip width ~ 5.7 N)
CARD_BOW_RAD = 0.03  # built-in bow at each hinge (the imperfection that decides the buckling side)
HOLDER_LENGTH = 0.10  # m along x
HOLDER_WALL = 0.006  # m thick (y)
HOLDER_HEIGHT = 0.015  # m
HOLDER_GAP = 0.003  # m between the walls (the card is 0.5 mm thick)
PARK_Z = -1.6  # m: parked bodies float here, below the floor, out of every camera's view
PARK_SPACING = 0.25  # m between parked bodies
MARKER_RADIUS = 0.025  # m, the place-target decal (visual only)
# Contact impedance of the objects (they have contact priority over the fingers and the table):
# closer to 1 than the cell's default (0.95 0.99), so that MuJoCo's soft friction creeps less
# under a sustained load (a held 0.2 kg box at 1.4x the grip it needs: ~1.4 mm/s at the
# default, ~0.5 mm/s here); stiffer still (0.99 0.999) made the 15 g objects unstable.
CONTACT_SOLIMP = "0.98 0.995 0.001"


def cm_label(width_cm: float) -> str:
    return f"{width_cm:g}cm"


@dataclass(frozen=True, slots=True)
class ObjectSpec:
    """One graspable object. Sizes in metres: ``width`` across the grasp (x), ``depth`` along y."""

    name: str
    kind: Kind
    width: float
    depth: float
    height: float
    mass: float
    friction: float
    rgba: tuple[float, float, float, float]

    @property
    def fragile(self) -> bool:
        return self.kind in ("tofu", "card")

    @property
    def body(self) -> str:
        return "object" if self.name == "default" else f"object_{self.name}"


def _solid(shape: Literal["box", "cylinder"], width_cm: float) -> ObjectSpec:
    w = width_cm / 100.0
    # heavier and more slippery with size (box-4cm is the foundation's default object)
    mass = {1.0: 0.015, 1.5: 0.022, 2.0: 0.035, 3.0: 0.06, 4.0: 0.05, 5.0: 0.14, 6.0: 0.20}[width_cm]
    friction = {1.0: 0.9, 1.5: 0.9, 2.0: 0.85, 3.0: 0.8, 4.0: 0.9, 5.0: 0.6, 6.0: 0.45}[width_cm]
    height = 0.05 if width_cm < 2.0 else 0.06
    if shape == "cylinder":
        mass *= math.pi / 4.0  # same density as the box of that width
    colour = (0.2, 0.7, 0.3, 1.0) if shape == "box" else (0.25, 0.45, 0.85, 1.0)
    return ObjectSpec(f"{shape}-{cm_label(width_cm)}", shape, w, w, height, round(mass, 4), friction, colour)


def _catalogue() -> dict[str, ObjectSpec]:
    out: dict[str, ObjectSpec] = {}
    shapes: tuple[Literal["box", "cylinder"], ...] = ("box", "cylinder")
    for shape in shapes:
        for wcm in WIDTHS_CM:
            spec = _solid(shape, wcm)
            out[spec.name] = spec
    out["tofu"] = ObjectSpec("tofu", "tofu", 0.05, 0.05, 0.04, 0.12, 0.30, (0.96, 0.94, 0.86, 1.0))
    out["card"] = ObjectSpec(
        "card", "card", CARD_WIDTH, CARD_THICKNESS, CARD_HEIGHT, CARD_MASS, 0.5, (0.92, 0.92, 0.95, 1.0)
    )
    return out


CATALOGUE: dict[str, ObjectSpec] = _catalogue()
VARIANTS: tuple[str, ...] = tuple(CATALOGUE)
SEEN: tuple[str, ...] = tuple(f"{shape}-{cm_label(w)}" for shape in ("box", "cylinder") for w in SEEN_WIDTHS_CM)


def default_spec(
    shape: Literal["box", "cylinder"], width: float, height: float, mass: float, friction: float
) -> ObjectSpec:
    """The configured object of ``hal.sim.object`` (the foundation's tabletop object)."""
    return ObjectSpec("default", shape, width, width, height, mass, friction, (0.2, 0.7, 0.3, 1.0))


# --------------------------------------------------------------------------- MJCF


def _f(values: Sequence[float]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _rgba(spec: ObjectSpec) -> str:
    return _f(spec.rgba)


def park_position(index: int) -> tuple[float, float, float]:
    return (-1.5 + PARK_SPACING * index, 1.5, PARK_Z)


def object_mjcf(spec: ObjectSpec, park_index: int) -> str:
    """The free body of one variant, parked (weightless, below the floor) until it is drawn."""
    pos = _f(park_position(park_index))
    name = spec.body
    fr = f'friction="{spec.friction:.6g} 0.005 0.0001" priority="1" condim="4" solimp="{CONTACT_SOLIMP}"'
    if spec.kind == "card":
        return _card_mjcf(spec, pos, fr)
    if spec.kind == "cylinder":
        geom = f'type="cylinder" size="{_f([spec.width / 2, spec.height / 2])}"'
    else:
        geom = f'type="box" size="{_f([spec.width / 2, spec.depth / 2, spec.height / 2])}"'
    material = ' material="object"' if spec.name == "default" else f' rgba="{_rgba(spec)}"'
    extra = ""
    if spec.kind == "tofu":
        # the touch sensor's volume covers the side faces and leaves out the base (the table's contacts)
        hx, hy, hz = spec.width / 2 + 0.003, spec.depth / 2 + 0.003, spec.height / 2 - 0.002
        extra = (
            f'\n      <site name="{name}_skin" type="box" pos="0 0 0.003" size="{_f([hx, hy, hz])}" rgba="0 0 0 0"/>'
        )
    return f"""
    <body name="{name}" pos="{pos}" gravcomp="1">
      <freejoint name="{name}_free"/>
      <geom name="{name}" {geom} mass="{spec.mass:.6g}" {fr}{material}/>{extra}
    </body>"""


def _card_mjcf(spec: ObjectSpec, pos: str, fr: str) -> str:
    name = spec.body
    strip = spec.width / CARD_STRIPS
    m = spec.mass / CARD_STRIPS
    half = _f([strip / 2, spec.depth / 2, spec.height / 2])
    geom = f'type="box" size="{half}" mass="{m:.6g}" {fr} rgba="{_rgba(spec)}"'
    joint = (
        f'type="hinge" axis="0 0 1" stiffness="{CARD_HINGE_STIFFNESS:.6g}" damping="0.0004" armature="2e-6" '
        f'range="-1.2 1.2"'
    )
    # middle strip = the free root; the outer strips hinge on its vertical edges. Their rest
    # angles (springref) carry the built-in bow, opposite on the two sides: a gentle arc.
    return f"""
    <body name="{name}" pos="{pos}" gravcomp="1">
      <freejoint name="{name}_free"/>
      <geom name="{name}" {geom}/>
      <body name="{name}_left" pos="{-strip / 2:.6g} 0 0" gravcomp="1">
        <joint name="{name}_hinge_left" {joint} springref="{CARD_BOW_RAD:.6g}"/>
        <geom name="{name}_left" pos="{-strip / 2:.6g} 0 0" {geom}/>
      </body>
      <body name="{name}_right" pos="{strip / 2:.6g} 0 0" gravcomp="1">
        <joint name="{name}_hinge_right" {joint} springref="{-CARD_BOW_RAD:.6g}"/>
        <geom name="{name}_right" pos="{strip / 2:.6g} 0 0" {geom}/>
      </body>
    </body>"""


def holder_mjcf(name: str, park_index: int) -> str:
    """A slot holder for the card: two walls on a mocap body (moved at reset)."""
    off = HOLDER_GAP / 2 + HOLDER_WALL / 2
    size = _f([HOLDER_LENGTH / 2, HOLDER_WALL / 2, HOLDER_HEIGHT / 2])
    z = HOLDER_HEIGHT / 2
    return f"""
    <body name="{name}" mocap="true" pos="{_f(park_position(park_index))}">
      <geom name="{name}_front" type="box" pos="0 {-off:.6g} {z:.6g}" size="{size}" rgba="0.45 0.3 0.2 1"
            friction="0.6 0.005 0.0001"/>
      <geom name="{name}_back" type="box" pos="0 {off:.6g} {z:.6g}" size="{size}" rgba="0.45 0.3 0.2 1"
            friction="0.6 0.005 0.0001"/>
    </body>"""


def marker_mjcf(name: str, park_index: int) -> str:
    """The place target: a thin decal on the table (no collisions)."""
    return f"""
    <body name="{name}" mocap="true" pos="{_f(park_position(park_index))}">
      <geom name="{name}" type="cylinder" size="{MARKER_RADIUS:.6g} 0.00025" pos="0 0 0.00025"
            contype="0" conaffinity="0" rgba="0.9 0.2 0.2 0.6"/>
    </body>"""


def card_contact_excludes(spec: ObjectSpec) -> str:
    n = spec.body
    return f'    <exclude body1="{n}_left" body2="{n}_right"/>'


def tofu_sensor(spec: ObjectSpec) -> str:
    return f'    <touch name="{spec.body}_grip" site="{spec.body}_skin"/>'


# --------------------------------------------------------------------------- fragile-object models


class TofuModel:
    """Crush detection from the measured normal force of the finger contacts (touch sensor).

    ``step`` runs after every physics step while the tofu is on the table: one filter update
    and a comparison (a few hundred nanoseconds of Python).
    """

    def __init__(self, model: mujoco.MjModel, spec: ObjectSpec, break_force: float, timestep: float) -> None:
        sid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{spec.body}_grip"))
        if sid < 0:
            raise ValueError(f"the scene has no touch sensor {spec.body}_grip for the tofu")
        self.adr = int(model.sensor_adr[sid])
        self.geom = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, spec.body))
        self.break_force = float(break_force)
        self.alpha = min(1.0, timestep / TOFU_FILTER_S)
        self.rgba0 = np.array(spec.rgba, dtype=np.float32)
        self.reset(model)

    def reset(self, model: mujoco.MjModel) -> None:
        self.force = 0.0  # filtered grip force (N, one finger's share)
        self.peak = 0.0
        self.damaged = False
        self.damage_value = 0.0
        model.geom_rgba[self.geom] = self.rgba0

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        f = 0.5 * float(data.sensordata[self.adr])
        self.force += self.alpha * (f - self.force)
        if self.force > self.peak:
            self.peak = self.force
            if not self.damaged and self.force > self.break_force:
                self.damaged = True
                self.damage_value = self.force
                model.geom_rgba[self.geom] = (0.55, 0.42, 0.25, 1.0)

    def describe(self) -> str:
        return f"tofu crushed (grip force {self.damage_value:.1f} N > {self.break_force:g} N)"


class CardModel:
    """Crease detection from the bend of the card's hinges beyond their rest shape."""

    def __init__(self, model: mujoco.MjModel, spec: ObjectSpec, crease_deg: float) -> None:
        self.qadr: list[int] = []
        self.jids: list[int] = []
        for side in ("left", "right"):
            jid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{spec.body}_hinge_{side}"))
            if jid < 0:
                raise ValueError(f"the scene has no card hinge {spec.body}_hinge_{side}")
            self.jids.append(jid)
            self.qadr.append(int(model.jnt_qposadr[jid]))
        self.rest0 = np.array([CARD_BOW_RAD, -CARD_BOW_RAD])
        self.limit = math.radians(crease_deg)
        self.crease_deg = float(crease_deg)
        self.geoms = [
            int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g))
            for g in (spec.body, f"{spec.body}_left", f"{spec.body}_right")
        ]
        self.rgba0 = np.array(spec.rgba, dtype=np.float32)
        self.reset(model)

    def reset(self, model: mujoco.MjModel) -> None:
        for q, r in zip(self.qadr, self.rest0, strict=True):
            model.qpos_spring[q] = r
        for g in self.geoms:
            model.geom_rgba[g] = self.rgba0
        self.peak = 0.0  # rad beyond the rest shape
        self.damaged = False
        self.damage_value = 0.0

    def rest_qpos(self) -> np.ndarray:
        return self.rest0.copy()

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        a, b = self.qadr
        bend = max(abs(float(data.qpos[a]) - self.rest0[0]), abs(float(data.qpos[b]) - self.rest0[1]))
        if bend > self.peak:
            self.peak = bend
            if not self.damaged and bend > self.limit:
                self.damaged = True
                self.damage_value = bend
                for q in self.qadr:  # the crease stays: the hinges keep the bent shape
                    model.qpos_spring[q] = data.qpos[q]
                for g in self.geoms:
                    model.geom_rgba[g] = (0.75, 0.72, 0.6, 1.0)

    def describe(self) -> str:
        return f"card creased (bent {math.degrees(self.damage_value):.1f} deg > {self.crease_deg:g} deg)"


FragileModel = TofuModel | CardModel
