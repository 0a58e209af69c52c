"""Calligraphy Writing: take a brush from its rack, write a horizontal stroke on a platform.

Scene (one ``hw.sim.scene.SceneElement``, "calligraphy"):

* **brush rack** (static, on the table): a fork plate whose slot opens toward -x; the brush
  hangs in the slot by a square collar on its handle, tip down, so it always hangs plumb,
  with 4 cm of handle above the collar for the fingers.
* **brush** (free body): a round handle (capsule; 8/10/12 mm seen, 6 and 14 mm unseen) and a
  bristle tuft (15/25 mm seen, 20/30 mm unseen) on a spring-loaded slide along the handle
  axis: stiffness ``0.5 N / (0.5 c_full) * d / 10 mm`` with ``c_full`` = 40 % of the bristle
  length, hard stop at 60 %; compression is measured from the tuft's hanging rest. Pressing
  the tip compresses the tuft and the force goes through the handle into the fin-ray
  fingers, which hold the handle along their out-of-plane axis (gripper-root z up), so the
  VDF's dz channels respond to it. Every brush is the same body: ``reset`` sets the drawn
  variant's sizes, positions and spring (the model is compiled at the largest size, so the
  collision bounds stay conservative).
* **platform** (mocap body) with the **paper** (a thin box with a 2-D texture). The variant's
  ``@h<k>`` puts the paper ``platform_base_m + k cm`` above the table: k = 0..4 is the
  training range (seen), k = -2 the out-of-range low platform (unseen).

Ink (:mod:`vista_rt.tasks.stroke`): every ``INK_PERIOD_S`` of sim time the tip is sampled;
touching the paper it inks with a width that grows with the tuft's compression. The paper
image (0.5 mm per pixel) is copied into the paper texture at most every ``TEXTURE_PERIOD_S``
(only the inked box; ``world.mark_texture_dirty``) so the cameras see the stroke.

Disturbance ``platform-shift``: once the tip has travelled ``shift_after_mm`` on the paper,
the evaluator's ``tick`` schedules a platform move of ``shift_m`` (up, down or random) over
``shift_duration_s``; the scene's ``on_step`` plays it out smoothly at the physics rate.

Metrics: HSR (the brush was picked and is held at the end, never dropped on the way; put
back in its rack also counts), WSR (a stroke at least ``min_stroke_mm`` long), stroke length
and mean width (mm), LCR, Solidity, SQI = sqrt(LCR x Solidity) (definitions in
:mod:`vista_rt.tasks.stroke`). Success = HSR and WSR and SQI >= ``sqi_threshold``: a dot is
short whatever its SQI.
"""

from __future__ import annotations

import math
import re
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from hw.sim.scene import SceneElement
from vista_rt.runtime.service import EpisodeOutcome
from vista_rt.tasks.base import MetricSpec, TaskEvaluator, resolve_variants
from vista_rt.tasks.stroke import EMPTY_METRICS, InkModel, InkParams, PaperGeometry, PaperImage, StrokeMetrics

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from hw.sim.world import SimWorld
    from vista_rt.config import Config
    from vista_rt.policy.base import Policy

log = structlog.get_logger(__name__)

TASK_NAME = "calligraphy"
DISTURBANCE_SHIFT = "platform-shift"

SEEN_BRUSHES = ((8, 15), (8, 25), (10, 15), (10, 25), (12, 15), (12, 25))  # (handle mm, bristles mm)
UNSEEN_BRUSHES = ((6, 20), (14, 30))
SEEN_HEIGHTS = (0, 1, 2, 3, 4)  # cm above platform_base_m
UNSEEN_HEIGHTS = (-2,)
_VARIANT_RE = re.compile(r"^brush-(\d+)mm-(\d+)mm@h(-?\d+)$")

# geometry (metres)
RACK_XY = (0.20, -0.20)
RACK_NOISE = 0.008
PLATFORM_XY = (0.08, -0.335)
PLATFORM_NOISE = 0.008
PLATFORM_HALF = (0.13, 0.08, 0.05)
PAPER_HALF = (0.12, 0.07)
PAPER_THICKNESS = 0.0005
PAPER_RESOLUTION = 0.0005
PLATE_TOP = 0.10  # rack fork plate top above the table
PLATE_HALF_T = 0.0025
SLOT_HALF = 0.0085
HANDLE_LEN = 0.075
COLLAR_Z = 0.03  # collar bottom above the ferrule (tuft root)
COLLAR_HALF = (0.013, 0.013, 0.0015)
TIP_RADIUS = 0.0015
MAX_D = max(d for d, _ in SEEN_BRUSHES + UNSEEN_BRUSHES) / 1000
MAX_BRISTLE = max(b for _, b in SEEN_BRUSHES + UNSEEN_BRUSHES) / 1000
TUFT_MASS = 0.0023  # kg, bristles + tip
GRAVITY = 9.81
F_REF = 0.5  # N that compresses a 10 mm brush's tuft to half its full-width compression

INK_PERIOD_S = 0.01
TEXTURE_PERIOD_S = 0.1
CONTACT_TOL = 0.0003  # m tip above the paper that still counts as touching

PAPER_RGB = (246, 242, 230)
INK_RGB = (18, 18, 24)
_LUT = np.array([PAPER_RGB] * 255 + [INK_RGB], dtype=np.uint8)  # paper image value -> texture colour


# ---------------------------------------------------------------------------- options


class CalligraphyOptions(BaseModel):
    """``task.options`` of the calligraphy task."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    platform_base_m: float = Field(0.03, ge=0.025, le=0.06)  # paper height (m) of platform h0
    min_stroke_mm: float = Field(50.0, gt=0, le=200)  # WSR: the stroke is at least this long
    sqi_threshold: float = Field(0.8, ge=0, le=1)  # success needs SQI >= this
    stroke_mm: float = Field(90.0, ge=20, le=150)  # the stroke the expert writes (mm)
    shift_m: float = Field(0.01, gt=0, le=0.02)  # platform-shift amplitude
    shift_duration_s: float = Field(0.5, gt=0, le=5)
    shift_direction: Literal["random", "up", "down"] = "random"
    shift_after_mm: float = Field(20.0, ge=0, le=150)  # tip travel on paper before the shift
    stroke_dir: Path | None = None  # write each episode's paper image here (PNG)


def parse_options(raw: dict[str, Any]) -> CalligraphyOptions:
    """Validate ``task.options``; raises ``vista_rt.configio.ConfigError`` (one line per problem)."""
    from vista_rt.configio import ConfigError

    try:
        return CalligraphyOptions.model_validate(raw)
    except ValidationError as exc:
        known = ", ".join(CalligraphyOptions.model_fields)
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"]) or "?"
            if err["type"] == "extra_forbidden":
                lines.append(f"task.options.{key}: unknown key for task 'calligraphy' (expected one of {known})")
            else:
                lines.append(f"task.options.{key}: got {err.get('input')!r} ({err['msg']})")
        raise ConfigError(lines) from exc


# ---------------------------------------------------------------------------- variants


@dataclass(frozen=True, slots=True)
class Variant:
    name: str
    diameter: float  # handle, m
    bristle: float  # tuft length, m
    height_cm: int  # platform offset above platform_base_m

    @property
    def c_full(self) -> float:
        return 0.4 * self.bristle

    @property
    def stiffness(self) -> float:
        return F_REF / (0.5 * self.c_full) * (self.diameter / 0.010)

    @property
    def c_max(self) -> float:
        return 0.6 * self.bristle

    @property
    def tuft_radius(self) -> float:
        return 0.35 * self.diameter

    def ink(self) -> InkParams:
        return InkParams(w_tip=0.001, w_full=2 * self.tuft_radius, c_full=self.c_full)


def variant_name(d_mm: int, b_mm: int, h: int) -> str:
    return f"brush-{d_mm}mm-{b_mm}mm@h{h}"


def parse_variant(name: str) -> Variant:
    m = _VARIANT_RE.match(name)
    if m is None:
        raise ValueError(f"calligraphy variant {name!r} is not of the form brush-<d>mm-<b>mm@h<k>")
    d, b, h = int(m.group(1)), int(m.group(2)), int(m.group(3))
    return Variant(name, d / 1000, b / 1000, h)


def all_variant_names() -> list[str]:
    brushes = SEEN_BRUSHES + UNSEEN_BRUSHES
    return [variant_name(d, b, h) for d, b in brushes for h in SEEN_HEIGHTS + UNSEEN_HEIGHTS]


def seen_variant_names() -> list[str]:
    return [variant_name(d, b, h) for d, b in SEEN_BRUSHES for h in SEEN_HEIGHTS]


# ---------------------------------------------------------------------------- scene


def _f(values: Any) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


@dataclass(slots=True)
class _Shift:
    t0: float
    delta: float
    duration: float


_SCENES: weakref.WeakKeyDictionary[Any, CalligraphyScene] = weakref.WeakKeyDictionary()


class CalligraphyScene:
    """The scene element, its per-episode variant and the ink on the paper."""

    def __init__(self, variants: list[str], options: CalligraphyOptions) -> None:
        if not variants:
            raise ValueError("the calligraphy scene needs at least one variant")
        known = all_variant_names()
        unknown = [v for v in variants if v not in known]
        if unknown:
            raise ValueError(f"unknown calligraphy variants {unknown}; expected names like {known[0]!r}")
        self.variants = [parse_variant(v) for v in variants]
        self.options = options
        self.variant = self.variants[0]
        geometry = PaperGeometry(PLATFORM_XY, PAPER_HALF, PAPER_RESOLUTION)
        self.paper = PaperImage(geometry)
        self.ink = InkModel(self.variant.ink(), self.paper, np.random.default_rng(0))
        self.platform_xy = PLATFORM_XY
        self.rack_xy = RACK_XY
        self.paper_z0 = options.platform_base_m
        self.shift_sign = 1.0
        self._shift: _Shift | None = None
        self.shift_applied = 0.0
        self._world: Any = None
        self._ids: dict[str, int] = {}
        self._ink_every = 1
        self._tex_every = 1
        self._steps = 0
        self._hang = 0.0
        self._mocap = self._tip_site = self._slide_q = 0
        self._brush_geoms = np.zeros(0, dtype=np.int64)
        self._paper_now = self.paper_z0
        self._sheet = (0.0, 0.0, 0.0, 0.0)  # centre x, y and half sizes of the sheet
        self._tex_version = -1
        self._last_tip: tuple[float, float] | None = None
        self.contact_travel = 0.0  # m the tip has moved while touching the paper
        self.tip_contact = False
        self.compression = 0.0

    # -------------------------------------------------------------- MJCF
    def element(self) -> SceneElement:
        h, w = self.paper.geometry.shape
        r_max = MAX_D / 2
        rack_arm_y = SLOT_HALF + 0.008
        z_plate = PLATE_TOP - PLATE_HALF_T
        assets = f"""
    <texture name="paper_tex" type="2d" builtin="flat" width="{w}" height="{h}" rgb1="1 1 1" rgb2="1 1 1"/>
    <material name="paper" texture="paper_tex" texrepeat="1 1" texuniform="false"/>
    <material name="brush_handle" rgba="0.55 0.32 0.14 1"/>
    <material name="brush_collar" rgba="0.75 0.65 0.2 1"/>
    <material name="brush_tuft" rgba="0.08 0.08 0.1 1"/>
    <material name="rack" rgba="0.35 0.36 0.4 1"/>
    <material name="platform" rgba="0.5 0.52 0.58 1"/>"""
        worldbody = f"""
    <body name="platform" mocap="true" pos="{_f([*PLATFORM_XY, self.paper_z0])}">
      <geom name="platform" type="box" size="{_f(PLATFORM_HALF)}"
            pos="{_f([0, 0, -PAPER_THICKNESS - PLATFORM_HALF[2]])}" material="platform"/>
      <geom name="paper" type="box" size="{_f([*PAPER_HALF, PAPER_THICKNESS / 2])}"
            pos="{_f([0, 0, -PAPER_THICKNESS / 2])}" material="paper" friction="0.1 0.005 0.0001"/>
    </body>
    <body name="brush_rack" pos="{_f([*RACK_XY, 0])}">
      <geom name="rack_arm_l" type="box" size="{_f([0.0225, 0.008, PLATE_HALF_T])}"
            pos="{_f([-0.0025, -rack_arm_y, z_plate])}" material="rack"/>
      <geom name="rack_arm_r" type="box" size="{_f([0.0225, 0.008, PLATE_HALF_T])}"
            pos="{_f([-0.0025, rack_arm_y, z_plate])}" material="rack"/>
      <geom name="rack_back" type="box" size="{_f([0.008, rack_arm_y + 0.008, PLATE_HALF_T])}"
            pos="{_f([0.028, 0, z_plate])}" material="rack"/>
      <geom name="rack_post" type="box" size="{_f([0.008, 0.02, z_plate / 2])}"
            pos="{_f([0.028, 0, z_plate / 2])}" material="rack"/>
      <geom name="rack_foot" type="box" size="0.03 0.025 0.003" pos="0.02 0 0.003" material="rack"/>
    </body>
    <body name="brush" pos="{_f([*RACK_XY, PLATE_TOP - COLLAR_Z])}">
      <freejoint name="brush_free"/>
      <geom name="brush_handle" type="capsule" size="{_f([r_max, HANDLE_LEN / 2 - r_max])}"
            pos="{_f([0, 0, HANDLE_LEN / 2])}" mass="0.012" friction="1.5 0.005 0.0001" condim="4"
            solimp="0.99 0.9999 0.001" solmix="1000"
            material="brush_handle"/>
      <geom name="brush_collar" type="box" size="{_f(COLLAR_HALF)}" pos="{_f([0, 0, COLLAR_Z + COLLAR_HALF[2]])}"
            mass="0.003" material="brush_collar"/>
      <body name="brush_tuft" pos="{_f([0, 0, -MAX_BRISTLE])}">
        <joint name="tuft_slide" type="slide" axis="0 0 1" range="-0.002 {0.6 * MAX_BRISTLE:.6g}"
               stiffness="100" springref="0" damping="0.8" armature="0.0005"/>
        <geom name="brush_tuft" type="capsule" size="{_f([0.35 * MAX_D, MAX_BRISTLE / 2 - 0.35 * MAX_D])}"
              pos="{_f([0, 0, MAX_BRISTLE / 2])}" contype="0" conaffinity="0" mass="{TUFT_MASS - 0.0003:.6g}"
              material="brush_tuft"/>
        <geom name="brush_tip" type="sphere" size="{TIP_RADIUS:.6g}" pos="{_f([0, 0, TIP_RADIUS])}" mass="0.0003"
              friction="0.1 0.005 0.0001" condim="3" material="brush_tuft"/>
        <site name="brush_tip" pos="0 0 0" size="0.001"/>
      </body>
    </body>"""
        return SceneElement(
            name="calligraphy",
            assets=assets,
            worldbody=worldbody,
            on_step=self.on_step,
            reset=self.reset,
        )

    # -------------------------------------------------------------- model handles
    def _index(self, world: SimWorld) -> None:
        m = world.model

        def oid(kind: mujoco.mjtObj, name: str) -> int:
            i = int(mujoco.mj_name2id(m, kind, name))
            if i < 0:
                raise ValueError(f"the calligraphy scene has no {kind.name} {name!r}")
            return i

        B, G, J, S, T = (
            mujoco.mjtObj.mjOBJ_BODY,
            mujoco.mjtObj.mjOBJ_GEOM,
            mujoco.mjtObj.mjOBJ_JOINT,
            mujoco.mjtObj.mjOBJ_SITE,
            mujoco.mjtObj.mjOBJ_TEXTURE,
        )
        ids = {
            "platform": oid(B, "platform"),
            "rack": oid(B, "brush_rack"),
            "brush": oid(B, "brush"),
            "tuft": oid(B, "brush_tuft"),
            "handle": oid(G, "brush_handle"),
            "tuft_geom": oid(G, "brush_tuft"),
            "tip_geom": oid(G, "brush_tip"),
            "paper_geom": oid(G, "paper"),
            "tip_site": oid(S, "brush_tip"),
            "slide": oid(J, "tuft_slide"),
            "tex": oid(T, "paper_tex"),
        }
        ids["collar"] = oid(G, "brush_collar")
        self._brush_geoms = np.array([ids["handle"], ids["collar"], ids["tip_geom"]])
        ids["mocap"] = int(m.body_mocapid[ids["platform"]])
        ids["slide_q"] = int(m.jnt_qposadr[ids["slide"]])
        ids["slide_v"] = int(m.jnt_dofadr[ids["slide"]])
        ids["brush_q"] = int(m.jnt_qposadr[m.body_jntadr[ids["brush"]]])
        self._ids = ids
        self._mocap, self._tip_site, self._slide_q = ids["mocap"], ids["tip_site"], ids["slide_q"]
        dt = float(m.opt.timestep)
        self._ink_every = max(1, round(INK_PERIOD_S / dt))
        self._tex_every = max(1, round(TEXTURE_PERIOD_S / dt))

    @property
    def ids(self) -> dict[str, int]:
        return dict(self._ids)

    @staticmethod
    def of(world: Any) -> CalligraphyScene:
        scene = _SCENES.get(world)
        if scene is None:
            raise ValueError("this simulated world has no calligraphy scene (task.name must be 'calligraphy')")
        return scene

    # -------------------------------------------------------------- episode reset
    def reset(self, world: SimWorld, rng: np.random.Generator) -> None:
        if self._world is not world:
            self._world = world
            _SCENES[world] = self
            self._index(world)
        m, d, ids = world.model, world.data, self._ids
        v = self.variants[int(rng.integers(len(self.variants)))]
        self.variant = v
        noise = rng.uniform(-1.0, 1.0, 4)
        self.rack_xy = (RACK_XY[0] + RACK_NOISE * noise[0], RACK_XY[1] + RACK_NOISE * noise[1])
        self.platform_xy = (PLATFORM_XY[0] + PLATFORM_NOISE * noise[2], PLATFORM_XY[1] + PLATFORM_NOISE * noise[3])
        self.paper_z0 = self.options.platform_base_m + 0.01 * v.height_cm
        direction = self.options.shift_direction
        self.shift_sign = {"up": 1.0, "down": -1.0}.get(direction, 1.0 if rng.random() < 0.5 else -1.0)
        ink_seed = int(rng.integers(2**31))
        # brush geometry of this variant (never larger than compiled: bounds stay conservative)
        r = v.diameter / 2
        m.geom_size[ids["handle"], :2] = (r, HANDLE_LEN / 2 - r)
        rt = v.tuft_radius
        m.geom_size[ids["tuft_geom"], :2] = (rt, v.bristle / 2 - rt)
        m.geom_pos[ids["tuft_geom"]] = (0.0, 0.0, v.bristle / 2)
        m.body_pos[ids["tuft"]] = (0.0, 0.0, -v.bristle)
        k = v.stiffness
        m.jnt_stiffness[ids["slide"]] = k
        m.jnt_range[ids["slide"]] = (-0.002, v.c_max)
        self._hang = TUFT_MASS * GRAVITY / k  # the spring's sag under the tuft's weight
        m.dof_damping[ids["slide_v"]] = 1.4 * math.sqrt(k * TUFT_MASS)
        # rack, brush hanging in it, platform
        m.body_pos[ids["rack"]] = (*self.rack_xy, 0.0)
        a = ids["brush_q"]
        d.qpos[a : a + 3] = (*self.rack_xy, PLATE_TOP - COLLAR_Z + 0.0002)
        d.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        d.qpos[ids["slide_q"]] = -self._hang
        d.mocap_pos[ids["mocap"]] = (*self.platform_xy, self.paper_z0)
        # ink
        self.paper.geometry = replace(self.paper.geometry, center_xy=self.platform_xy)
        self._sheet = (*self.platform_xy, *PAPER_HALF)
        self._paper_now = self.paper_z0
        self.ink.reset(v.ink(), np.random.default_rng(ink_seed))
        self._shift = None
        self.shift_applied = 0.0
        self._steps = 0
        self._last_tip = None
        self.contact_travel = 0.0
        self.tip_contact = False
        self.compression = 0.0
        self._upload(world)

    # -------------------------------------------------------------- disturbance
    def schedule_shift(self, t0: float, delta: float, duration: float) -> None:
        """Move the platform by ``delta`` (m) over ``duration`` (s) from sim time ``t0``."""
        if not (math.isfinite(delta) and math.isfinite(duration) and duration > 0):
            raise ValueError(f"platform shift needs a finite delta and duration > 0, got {delta!r}, {duration!r}")
        self._shift = _Shift(float(t0), float(delta), float(duration))

    @property
    def shift_scheduled(self) -> bool:
        return self._shift is not None

    def paper_z(self) -> float:
        """Current height of the paper surface (ground truth)."""
        return self._paper_now

    # -------------------------------------------------------------- per physics step
    def on_step(self, world: SimWorld) -> None:
        self._steps += 1
        sh = self._shift
        if sh is not None and self.shift_applied != sh.delta:
            a = min(1.0, max(0.0, (world.data.time - sh.t0) / sh.duration))
            self.shift_applied = sh.delta if a >= 1.0 else sh.delta * a * a * (3.0 - 2.0 * a)  # smoothstep
            self._paper_now = self.paper_z0 + self.shift_applied
            world.data.mocap_pos[self._mocap, 2] = self._paper_now
        if self._steps % self._ink_every == 0:
            self._sample_ink(world)
        if self._steps % self._tex_every == 0 and self.paper.version != self._tex_version:
            self._upload(world)

    def _sample_ink(self, world: SimWorld) -> None:
        d = world.data
        tip = d.site_xpos[self._tip_site]
        x, y, z = float(tip[0]), float(tip[1]), float(tip[2])
        c = float(d.qpos[self._slide_q]) + self._hang
        self.compression = c if c > 0.0 else 0.0
        touching = (
            z <= self._paper_now + CONTACT_TOL
            and abs(x - self._sheet[0]) < self._sheet[2]
            and abs(y - self._sheet[1]) < self._sheet[3]
        )
        self.tip_contact = touching
        if not touching:
            if self._last_tip is not None:
                self._last_tip = None
                self.ink.lift()
            return
        last = self._last_tip
        if last is not None:
            self.contact_travel += math.hypot(x - last[0], y - last[1])
        self._last_tip = (x, y)
        self.ink.sample(x, y, self.compression)

    def _upload(self, world: SimWorld) -> None:
        """Copy the inked part of the paper image into the paper texture (row 0 = the far,
        +y edge in both) and tell the cameras to re-upload it."""
        box = self.paper.take_dirty()
        self._tex_version = self.paper.version
        if box is None:
            return
        m, tex = world.model, self._ids["tex"]
        h, w = int(m.tex_height[tex]), int(m.tex_width[tex])
        adr = int(m.tex_adr[tex])
        u0, v0, u1, v1 = box
        view = m.tex_data[adr : adr + h * w * 3].reshape(h, w, 3)
        view[v0:v1, u0:u1] = _LUT[self.paper.ink[v0:v1, u0:u1]]
        world.mark_texture_dirty(tex)

    # -------------------------------------------------------------- ground truth helpers
    def brush_contacts(self, world: SimWorld) -> tuple[bool, bool]:
        """(the left finger touches the brush, the right finger touches the brush)."""
        d = world.data
        n = int(d.ncon)
        if n == 0:
            return False, False
        geoms = np.asarray(d.contact.geom).reshape(n, 2)
        on_brush = np.isin(geoms, self._brush_geoms)
        rows = geoms[on_brush[:, 0] != on_brush[:, 1]]
        if rows.shape[0] == 0:
            return False, False
        other = np.where(np.isin(rows[:, 0], self._brush_geoms), rows[:, 1], rows[:, 0])
        grp = world.geom_group[other]
        return bool((grp == 1).any()), bool((grp == 2).any())

    def brush_position(self, world: SimWorld) -> np.ndarray[Any, np.dtype[np.float64]]:
        return np.asarray(world.data.xpos[self._ids["brush"]], dtype=np.float64).copy()

    def rack_brush_position(self) -> tuple[float, float, float]:
        """Where the brush body hangs in the rack (its start pose)."""
        return (*self.rack_xy, PLATE_TOP - COLLAR_Z)


# ---------------------------------------------------------------------------- evaluator


class CalligraphyEvaluator:
    """HSR / WSR / stroke quality from ground truth; applies the platform-shift disturbance."""

    DROP_TICKS = 3  # consecutive ticks, after the pick, without both fingers on the brush nor it in its rack

    def __init__(self, world: SimWorld, scene: CalligraphyScene, options: CalligraphyOptions, disturbance: str | None):
        self.world = world
        self.scene = scene
        self.options = options
        self.shift = disturbance == DISTURBANCE_SHIFT
        self._reset_state()

    def _reset_state(self) -> None:
        self.picked = False
        self.dropped_at: float | None = None
        self.held_now = False
        self._lost = 0
        self._t0 = 0.0
        self._z0 = 0.0
        self._dz: list[float] = []
        self._comp: list[float] = []
        self.shift_at: float | None = None

    def start(self) -> None:
        self._reset_state()
        with self.world.lock:
            self._t0 = self.world.time
            self._z0 = float(self.scene.brush_position(self.world)[2])

    def tick(self, now: float) -> None:
        w, sc = self.world, self.scene
        with w.lock:
            left, right = sc.brush_contacts(w)
            z = float(sc.brush_position(w)[2])
            in_rack = self._in_rack()
            t = w.time
            touching = sc.tip_contact
            travel = sc.contact_travel
            comp = sc.compression
        self.held_now = left and right
        if self.held_now and z > self._z0 + 0.005:
            self.picked = True
        if self.picked and self.dropped_at is None:
            self._lost = 0 if self.held_now or in_rack else self._lost + 1  # put back: no drop
            if self._lost >= self.DROP_TICKS:
                self.dropped_at = t - self._t0
        if touching and self.held_now:
            gt = w.edge_ground_truth()
            dz_left = float(np.mean(gt.left[:, 2] - gt.left_rest[:, 2]))
            dz_right = float(np.mean(gt.right[:, 2] - gt.right_rest[:, 2]))
            dz = 0.5 * (dz_left + dz_right)
            self._dz.append(dz)
            self._comp.append(comp)
        if (
            self.shift
            and self.shift_at is None
            and not sc.shift_scheduled
            and travel * 1000 >= self.options.shift_after_mm
        ):
            delta = sc.shift_sign * self.options.shift_m
            with w.lock:
                sc.schedule_shift(w.time, delta, self.options.shift_duration_s)
            self.shift_at = t - self._t0
            log.info("calligraphy.platform_shift", delta_m=delta, at_s=round(self.shift_at, 3))

    def _in_rack(self) -> bool:
        p = self.scene.brush_position(self.world)
        home = self.scene.rack_brush_position()
        return bool(abs(p[2] - home[2]) < 0.005 and math.hypot(p[0] - home[0], p[1] - home[1]) < 0.01)

    def finish(self, chunk_done: bool, reason: str) -> EpisodeOutcome:
        o = self.options
        with self.world.lock:
            stroke = self.scene.paper.metrics() if self.scene.paper.ink.any() else EMPTY_METRICS
            returned = self._in_rack()
            image = self.scene.paper.ink.copy()
        hsr = self.picked and self.dropped_at is None and (self.held_now or returned)
        wsr = stroke.length_mm >= o.min_stroke_mm
        quality = stroke.sqi >= o.sqi_threshold
        success = hsr and wsr and quality
        metrics = {
            "success": float(success),
            "hsr": float(hsr),
            "wsr": float(wsr),
            **stroke.as_dict(),
            "dz_mean_mm": float(np.mean(self._dz) * 1000) if self._dz else 0.0,
            "dz_std_mm": float(np.std(self._dz) * 1000) if self._dz else 0.0,
            "compression_mm": float(np.mean(self._comp) * 1000) if self._comp else 0.0,
        }
        v = self.scene.variant
        info = {"variant": v.name, "disturbance": DISTURBANCE_SHIFT if self.shift else "none"}
        if self.shift:
            info["shift_mm"] = f"{self.scene.shift_applied * 1000:+.1f}"
        if o.stroke_dir is not None:
            self._save(image, v.name)
        why = self._reason(success, hsr, wsr, stroke, chunk_done, reason)
        return EpisodeOutcome(success, why, metrics, info)

    def _reason(self, success: bool, hsr: bool, wsr: bool, s: StrokeMetrics, chunk_done: bool, reason: str) -> str:
        o = self.options
        if success:
            return f"wrote a {s.length_mm:.0f} mm stroke, {s.width_mm:.1f} mm wide, SQI {s.sqi:.2f}"
        if not self.picked:
            return "brush never picked from the rack" + ("" if chunk_done else f" ({reason})")
        if self.dropped_at is not None:
            return f"brush dropped at {self.dropped_at:.1f} s"
        if not hsr:
            return "brush not held at the end"
        if s.ink_area_mm2 == 0:
            return "no ink on the paper: the brush never touched it" + ("" if chunk_done else f" ({reason})")
        if not wsr:
            return f"dot-like stroke: {s.length_mm:.1f} mm long (minimum {o.min_stroke_mm:.0f} mm), SQI {s.sqi:.2f}"
        return (
            f"poor stroke: SQI {s.sqi:.2f} < {o.sqi_threshold:.2f} "
            f"(LCR {s.lcr:.2f}, solidity {s.solidity:.2f}, {s.n_components} pieces)"
        )

    def _save(self, image: np.ndarray[Any, np.dtype[np.uint8]], variant: str) -> None:
        import cv2

        out = self.options.stroke_dir
        if out is None:
            return
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"t{self._t0:09.3f}_{variant}.png"
        cv2.imwrite(str(path), 255 - image)


# ---------------------------------------------------------------------------- task


class CalligraphyTask:
    """Calligraphy Writing (paper, section "Calligraphy Writing")."""

    name = TASK_NAME
    # the expert needs about 10.5 s (its wrist turns 109 deg at the guard's effective rate first)
    time_limit_s = 15.0
    metrics: Sequence[MetricSpec] = (
        MetricSpec("success", "SR"),
        MetricSpec("hsr", "HSR"),
        MetricSpec("wsr", "WSR"),
        MetricSpec("stroke_length_mm", "length (mm)", "mean"),
        MetricSpec("stroke_width_mm", "width (mm)", "mean"),
        MetricSpec("lcr", "LCR", "mean"),
        MetricSpec("solidity", "Solidity", "mean"),
        MetricSpec("sqi", "SQI", "mean"),
    )

    def variant_names(self) -> list[str]:
        return all_variant_names()

    def seen_variants(self) -> list[str]:
        return seen_variant_names()

    def default_variants(self) -> list[str]:
        return self.seen_variants()

    def disturbances(self) -> list[str]:
        return [DISTURBANCE_SHIFT]

    def options(self, cfg: Config) -> CalligraphyOptions:
        return parse_options(cfg.task.options)

    def scene_elements(self, cfg: Config) -> list[Any]:
        scene = CalligraphyScene(resolve_variants(self, cfg.task.variants), self.options(cfg))
        return [scene.element()]

    def expert(self, cfg: Config, hal: Hal) -> Policy:
        from vista_rt.policy.calligraphy_expert import calligraphy_expert_for

        return calligraphy_expert_for(cfg, hal)

    def evaluator(self, cfg: Config, world: Any) -> TaskEvaluator:
        # other disturbance names (camera-level ones) are applied elsewhere, not here
        return CalligraphyEvaluator(world, CalligraphyScene.of(world), self.options(cfg), cfg.task.disturbance)
