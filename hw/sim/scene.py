"""MJCF generation for the simulated robot cell, composable from scene elements.

The cell: a table whose top is at ``z = table_height`` in the world frame (= the arm's base
frame), the UR3 base at the origin, the gripper assembly (palm, wrist camera, two fin-ray-like
fingers), the global camera, and either the default graspable object or the bodies of the
:class:`SceneElement` values a task scene supplies.

The gripper body ``gripper_root`` *is* the gripper-root frame G of :mod:`hw.types`: +x from
the left finger to the right finger, +y along the fingers from root to tip, +z = x × y. It is
a free body welded to the mocap body ``arm_target`` that the simulated UR controller moves,
so every contact force on the gripper is real physics.

Each finger is a slide joint (coupled to the other one, driven by one force-limited position
actuator on the ``gripper_width`` tendon) carrying a rigid base and a chain of ``n_links``
links on spring hinges: ``{side}_bend_{k}`` about G's z-axis (in-plane, x-deformation) and
``{side}_twist_{k}`` about G's x-axis (out-of-plane, z-deformation). A spring tendon
``{side}_outer`` from the base's outer corner to the chain tip stands for the fin-ray's outer
edge and ribs (stiffness ``bend_stiffness / link_length**2``): pressing the middle of the inner
edge makes the tip fold toward the object, so the edge wraps around it, and the amount of
deformation grows with the grip force (defaults, 4 cm box: ~4 mm at 5 N, ~9 mm at 15 N,
~17 mm at 40 N). The link bodies' origins lie on the inner (contact) face, so their positions
are the inner-edge ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hw.config import HalConfig, SimCameraConfig, SimGripperConfig
from hw.errors import HalConfigError
from hw.types import FloatArray

if TYPE_CHECKING:
    from hw.sim.world import SimWorld

SIDES = ("left", "right")
GRIPPER_CONTYPE = 2  # gripper geoms: contype 2 / conaffinity 1 -> never collide with each other
GLOBAL_CAMERA_POS = (0.0, -0.78, 0.48)
GLOBAL_CAMERA_LOOKAT = (0.0, -0.30, 0.03)
TABLE_CENTER_XY = (0.0, -0.30)
TABLE_HALF_XY = (0.45, 0.40)
OUTER_EDGE_STIFFNESS_SCALE = 1.0  # outer-edge spring = scale * bend_stiffness / link_length^2 (N/m)


@dataclass(frozen=True)
class SceneElement:
    """A piece of scene a task adds to the cell: MJCF fragments plus optional hooks.

    Each fragment is inserted verbatim into the matching section of the generated model.
    ``on_step(world)`` runs after every physics step with ``world.lock`` held;
    ``reset(world, rng)`` runs at every episode reset after the arm, gripper and data reset.
    When any element is given, the default graspable object is left out.
    """

    name: str
    assets: str = ""
    defaults: str = ""
    worldbody: str = ""
    contact: str = ""
    equality: str = ""
    tendon: str = ""
    actuator: str = ""
    sensor: str = ""
    on_step: Callable[[SimWorld], None] | None = None
    reset: Callable[[SimWorld, np.random.Generator], None] | None = None


@dataclass(frozen=True)
class GripperGeometry:
    """Dimensions of the simulated gripper (metres, in the gripper-root frame G)."""

    n_links: int
    finger_length: float
    link_thickness: float = 0.004  # x extent of an edge link behind the contact face
    finger_width: float = 0.022  # z extent of the fingers
    finray_depth: float = 0.025  # x distance from the inner face to the outer edge at the root
    palm_half: tuple[float, float, float] = (0.075, 0.02, 0.02)
    palm_gap: float = 0.008  # y distance between the palm and the finger roots
    flange_offset: float = 0.07  # tool flange at y = -flange_offset in G
    wrist_camera_pos: tuple[float, float, float] = (0.0, -0.04, 0.075)
    wrist_camera_lookat: tuple[float, float, float] = (0.0, 0.045, 0.0)

    @staticmethod
    def from_config(cfg: SimGripperConfig) -> GripperGeometry:
        return GripperGeometry(n_links=cfg.finger.n_links, finger_length=cfg.finger.length)

    @property
    def link_length(self) -> float:
        return self.finger_length / self.n_links

    @property
    def T_tcp_groot(self) -> FloatArray:
        """G in the TCP frame. The TCP sits between the fingertips (G y = finger_length) and
        its z-axis (the tool axis) runs along G's +y; tcp x = G x."""
        out = np.eye(4)
        out[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
        out[:3, 3] = (0.0, 0.0, -self.finger_length)
        return out

    @property
    def T_tcp_flange(self) -> FloatArray:
        """The tool flange in the TCP frame: a pure offset along the tool axis."""
        out = np.eye(4)
        out[2, 3] = -(self.finger_length + self.flange_offset)
        return out


def _f(values: Sequence[float]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def lookat_xyaxes(pos: Sequence[float], target: Sequence[float], up: Sequence[float]) -> str:
    """MuJoCo ``xyaxes`` for a camera at ``pos`` looking at ``target`` (MuJoCo cameras look
    along their -z axis with +y up in the image)."""
    p, t, u = (np.asarray(v, dtype=np.float64) for v in (pos, target, up))
    fwd = t - p
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, u)
    nx = float(np.linalg.norm(x))
    if nx < 1e-9:
        raise HalConfigError(f"camera up vector {tuple(u)} is parallel to its viewing direction")
    x /= nx
    y = np.cross(x, fwd)
    return _f([*x, *y])


def _finger(side: str, g: GripperGeometry, cfg: SimGripperConfig) -> str:
    sign = -1.0 if side == "left" else 1.0  # direction of opening, and "behind the contact face"
    n, ll, t = g.n_links, g.link_length, g.link_thickness
    hz = g.finger_width / 2
    wmin, wmax = cfg.width_min / 2, cfg.width_max / 2
    base_x = sign * (g.finray_depth + t) / 2
    lines = [
        f'<body name="{side}_finger" pos="0 0 0" gravcomp="1">',
        f'  <joint name="{side}_slide" type="slide" axis="{_f([sign, 0, 0])}" range="{wmin:.6g} {wmax:.6g}" '
        f'armature="0.15" damping="2"/>',
        f'  <geom name="{side}_base" class="gripper" type="box" pos="{_f([base_x, -0.004, 0])}" '
        f'size="{_f([(g.finray_depth + t) / 2, 0.004, hz])}" mass="0.03" material="finger_base"/>',
        f'  <site name="{side}_anchor" pos="{_f([sign * g.finray_depth, 0, 0])}" size="0.002"/>',
    ]
    indent = "  "
    for k in range(n):
        pos = "0 0 0" if k == 0 else f"0 {ll:.6g} 0"
        lines += [
            f'{indent}<body name="{side}_link_{k}" pos="{pos}" gravcomp="1">',
            f'{indent}  <joint name="{side}_bend_{k}" class="bend"/>',
            f'{indent}  <joint name="{side}_twist_{k}" class="twist"/>',
            f'{indent}  <geom name="{side}_edge_{k}" class="edge" pos="{_f([sign * t / 2, ll / 2, 0])}" '
            f'size="{_f([t / 2, ll / 2, hz])}"/>',
        ]
        indent += "  "
    lines.append(f'{indent}<site name="{side}_tip" pos="0 {ll:.6g} 0" size="0.002"/>')
    for _ in range(n):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines.append("</body>")
    return "\n".join("        " + ln for ln in lines)


def _gripper(cfg: SimGripperConfig, cam: SimCameraConfig | None, g: GripperGeometry) -> str:
    ph = g.palm_half
    palm_y = -(g.palm_gap + ph[1])
    flange_len = g.flange_offset - (g.palm_gap + 2 * ph[1])
    camera = ""
    if cam is not None:
        cx, cy, cz = g.wrist_camera_pos
        xy = lookat_xyaxes(g.wrist_camera_pos, g.wrist_camera_lookat, (0.0, 0.0, 1.0))
        housing_z = cz + 0.012
        camera = (
            f'      <camera name="wrist" pos="{_f(g.wrist_camera_pos)}" xyaxes="{xy}" fovy="{cam.fovy_deg:.6g}"/>\n'
            f'      <geom name="wrist_camera_body" class="gripper" type="box" '
            f'pos="{_f([cx, cy - 0.014, housing_z])}" size="0.021 0.0115 0.0125" mass="0.04" material="camera"/>\n'
            f'      <geom name="wrist_camera_bracket" class="gripper" type="box" '
            f'pos="{_f([cx, cy - 0.014, (ph[2] + housing_z) / 2])}" '
            f'size="{_f([0.008, 0.006, (housing_z - ph[2]) / 2])}" mass="0.02" material="camera"/>\n'
        )
    return f"""
    <body name="arm_target" mocap="true"/>
    <body name="gripper_root" gravcomp="1">
      <freejoint name="gripper_free"/>
      <geom name="palm" class="gripper" type="box" pos="{_f([0, palm_y, 0])}" size="{_f(ph)}" mass="0.5"
            material="palm"/>
      <geom name="flange" class="gripper" type="cylinder" pos="{_f([0, -g.flange_offset + flange_len / 2, 0])}"
            zaxis="0 1 0" size="{_f([0.0315, flange_len / 2])}" mass="0.2" material="flange"/>
      <site name="tcp" pos="0 {g.finger_length:.6g} 0" size="0.003" rgba="1 0 0 0.5"/>
{camera}{_finger("left", g, cfg)}
{_finger("right", g, cfg)}
    </body>"""


def _default_object(hal: HalConfig) -> str:
    obj = hal.sim.object
    z = hal.sim.table_height + obj.height / 2
    if obj.shape == "box":
        size = _f([obj.width / 2, obj.width / 2, obj.height / 2])
        geom_type = "box"
    else:
        size = _f([obj.width / 2, obj.height / 2])
        geom_type = "cylinder"
    return f"""
    <body name="object" pos="{_f([*obj.position, z])}">
      <freejoint name="object_free"/>
      <geom name="object" type="{geom_type}" size="{size}" mass="{obj.mass:.6g}"
            friction="{obj.friction:.6g} 0.005 0.0001" condim="4" material="object"/>
    </body>"""


def build_mjcf(hal: HalConfig, geometry: GripperGeometry, elements: Sequence[SceneElement] = ()) -> str:
    """The complete MJCF text of the cell."""
    sim = hal.sim
    if not isinstance(hal.gripper, SimGripperConfig):
        raise HalConfigError("the simulated world needs a sim gripper config")
    gcfg = hal.gripper
    fc = gcfg.finger
    cams: list[SimCameraConfig] = []
    global_cam = hal.cameras.global_
    if not isinstance(global_cam, SimCameraConfig):
        raise HalConfigError("the simulated world needs a sim global camera config")
    cams.append(global_cam)
    wrist = hal.cameras.wrist
    if wrist is not None and not isinstance(wrist, SimCameraConfig):
        raise HalConfigError("the simulated world needs a sim wrist camera config")
    if wrist is not None:
        cams.append(wrist)
    offw = max(c.width for c in cams)
    offh = max(c.height for c in cams)
    th = sim.table_height
    names = [e.name for e in elements]
    if len(set(names)) != len(names):
        raise HalConfigError(f"scene element names must be unique, got {names}")

    def section(attr: str) -> str:
        return "\n".join(str(getattr(e, attr)) for e in elements if getattr(e, attr))

    hinge_limit = 0.6
    # the outer edge + ribs as an axial spring; scaled with the hinge stiffness so that
    # bend_stiffness sets the whole finger's compliance
    outer_k = OUTER_EDGE_STIFFNESS_SCALE * fc.bend_stiffness / geometry.link_length**2
    outer_len = math.hypot(geometry.finray_depth, geometry.finger_length)
    outer_c = 2.0 * math.sqrt(outer_k * 0.05)
    bend_armature = 5e-5
    global_xy = lookat_xyaxes(GLOBAL_CAMERA_POS, GLOBAL_CAMERA_LOOKAT, (0.0, 0.0, 1.0))
    gpos = (GLOBAL_CAMERA_POS[0], GLOBAL_CAMERA_POS[1], GLOBAL_CAMERA_POS[2] + th)
    obj = "" if elements else _default_object(hal)
    width_kp = 4000.0
    width_kv = 2.0 * math.sqrt(width_kp * 0.35)
    return f"""<mujoco model="vista_sim_cell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sim.timestep:.6g}" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>
  <size memory="16M"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="{offw}" offheight="{offh}"/>
    <map znear="0.005" zfar="20"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <default class="gripper">
      <geom contype="{GRIPPER_CONTYPE}" conaffinity="1" condim="4" friction="{fc.friction:.6g} 0.005 0.0001"/>
      <default class="edge">
        <geom type="box" mass="0.003" material="edge"/>
      </default>
    </default>
    <default class="bend">
      <joint type="hinge" axis="0 0 1" stiffness="{fc.bend_stiffness:.6g}" springref="0"
             damping="{fc.damping:.6g}" armature="{bend_armature:.6g}" range="{-hinge_limit} {hinge_limit}"/>
    </default>
    <default class="outer">
      <tendon width="0.0015" rgba="0.2 0.35 0.6 1" stiffness="{outer_k:.6g}" springlength="{outer_len:.6g}"
              damping="{outer_c:.6g}"/>
    </default>
    <default class="twist">
      <joint type="hinge" axis="1 0 0" stiffness="{fc.twist_stiffness:.6g}" springref="0"
             damping="{fc.damping:.6g}" armature="{bend_armature:.6g}" range="{-hinge_limit} {hinge_limit}"/>
    </default>
{section("defaults")}
  </default>
  <asset>
    <material name="table" rgba="0.6 0.53 0.44 1"/>
    <material name="floor" rgba="0.3 0.3 0.32 1"/>
    <material name="palm" rgba="0.25 0.25 0.28 1"/>
    <material name="flange" rgba="0.6 0.6 0.62 1"/>
    <material name="camera" rgba="0.1 0.1 0.1 1"/>
    <material name="finger_base" rgba="0.2 0.35 0.6 1"/>
    <material name="edge" rgba="0.95 0.55 0.1 1"/>
    <material name="object" rgba="0.2 0.7 0.3 1"/>
    <material name="robot" rgba="0.7 0.72 0.75 1"/>
{section("assets")}
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 3" dir="0.2 0.3 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="box" pos="0 0 {th - 0.76:.6g}" size="3 3 0.01" material="floor"/>
    <geom name="table" type="box" pos="{_f([*TABLE_CENTER_XY, th - 0.02])}" size="{_f([*TABLE_HALF_XY, 0.02])}"
          material="table" friction="0.8 0.005 0.0001"/>
    <geom name="robot_base" type="cylinder" pos="0 0 {th + 0.045:.6g}" size="0.064 0.045" contype="0"
          conaffinity="0" material="robot"/>
    <camera name="global" pos="{_f(gpos)}" xyaxes="{global_xy}" fovy="{global_cam.fovy_deg:.6g}"/>
{_gripper(gcfg, wrist, geometry)}
{obj}
{section("worldbody")}
  </worldbody>
  <tendon>
    <fixed name="gripper_width">
      <joint joint="left_slide" coef="1"/>
      <joint joint="right_slide" coef="1"/>
    </fixed>
    <spatial name="left_outer" class="outer">
      <site site="left_anchor"/>
      <site site="left_tip"/>
    </spatial>
    <spatial name="right_outer" class="outer">
      <site site="right_anchor"/>
      <site site="right_tip"/>
    </spatial>
{section("tendon")}
  </tendon>
  <equality>
    <weld name="arm_weld" body1="arm_target" body2="gripper_root" relpose="0 0 0 1 0 0 0" solref="0.004 1"
          solimp="0.95 0.99 0.001"/>
    <joint name="finger_coupling" joint1="right_slide" joint2="left_slide" solref="0.004 1"/>
{section("equality")}
  </equality>
  <contact>
{section("contact")}
  </contact>
  <actuator>
    <position name="gripper" tendon="gripper_width" kp="{width_kp:.6g}" kv="{width_kv:.6g}"
              ctrlrange="{gcfg.width_min:.6g} {gcfg.width_max:.6g}"
              forcerange="{-gcfg.max_force:.6g} {gcfg.max_force:.6g}"/>
{section("actuator")}
  </actuator>
  <sensor>
{section("sensor")}
  </sensor>
</mujoco>
"""
