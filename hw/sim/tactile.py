"""Simulated visuo-tactile pad (GelSight / DM-Tac-like) on the fin-ray fingers: camera role
``"tactile"`` (registry backend ``hw.sim.tactile:TactileCamera``, config ``hal.cameras.tactile``).

The image is the gel on the inner face of one finger (``fingers: left`` / ``right``) or of both
side by side (``both``: the left pad in the left half of the image, the right pad in the right
half). Each half is the pad as the sensor's own camera behind the gel sees it: rows run along
the finger from the root (row 0) to the tip, columns across the finger's width (G's -z for the
left pad, +z for the right one: the two views mirror each other through the gripper's y-z plane).

Indentation comes from the MuJoCo contacts on the finger's pad geoms (``{side}_edge_{k}``) inside
the pad area, in pad coordinates (the contact point in its link's frame), so the fin-ray's
bending alone does not light the pad; contact does. The contacts of one pad geom with one other
geom form a patch (the box spanned by their points: MuJoCo puts a face-to-face contact's points
at the corners of the overlap) carrying their summed normal force as a uniform pressure; the gel
spreads it with a Gaussian footprint (``footprint_sigma``). The indentation is the spread
pressure times the gel's compliance, scaled so that a point load of ``F`` newtons indents the
gel by ``F / stiffness`` metres under the load, and saturates smoothly toward
``max_indentation``. The colour image is shaded like a GelSight image: surface normals from the
indentation gradient, lit by a red, a green and a blue light from three sides, on the flat gel's
background colour, darkened slightly where the gel is pressed in. A flat gel is one uniform
colour (:data:`BACKGROUND`). ``depth`` is the indentation in metres (0 where flat).

Geometry: the intrinsics describe a notional pinhole ``CAMERA_DISTANCE`` behind the first pad
of the image (the left one for ``both``); a pixel back-projected to that distance lands on its
point of the undeformed gel, and the extrinsics (parent ``gripper_root``) place that camera
at the fully open gripper (the pad moves by half the closing along G's x as the gripper closes).

Timing is the sim cameras' own (:class:`hw.sim.camera.SimCamera`, which this class extends):
frames are due at ``fps`` in sim time; lockstep reads take the contacts at the read's sim time
and compute on the device's worker thread; in real time the worker's pump produces them on
schedule. Faults ``camera_stop`` / ``camera_freeze`` with an empty target (every camera) apply.
Noise: ``read_noise`` (+-1 LSB, the sim cameras' seeded bank) and ``noise_std`` (Gaussian), both
from the camera's rng seeded by the world seed and every episode reset's seed.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Self

import numpy as np
import numpy.typing as npt
import structlog
from scipy.special import ndtr

from hw.config import SimCameraConfig, SimTactileConfig
from hw.errors import HalConfigError
from hw.interfaces import Camera
from hw.registry import BuildContext
from hw.sim.camera import SimCamera, _FrameRenderer, _Snapshot
from hw.sim.scene import GripperGeometry
from hw.types import DeviceInfo, Extrinsics, Float32Array, FloatArray, Intrinsics, UInt8Array

if TYPE_CHECKING:
    from hw.sim.gl import Int32Array
    from hw.sim.world import GripperContacts, SimWorld

log = structlog.get_logger(__name__)

ROLE = "tactile"
PARENT = "gripper_root"
CAMERA_DISTANCE = 0.02  # m, notional pinhole behind the gel (intrinsics / extrinsics only)
BACKGROUND = (118.0, 128.0, 140.0)  # RGB of the flat, lit gel
LIGHT_AZIMUTH_DEG = (90.0, 210.0, 330.0)  # red, green, blue lights around the pad (image axes)
LIGHT_ELEVATION_DEG = 35.0
SHADING_GAIN = 320.0  # 8-bit levels per unit change of n . L
DARKENING = 30.0  # levels at max_indentation (pressed gel scatters less light back)
_AREA_TOL = 5e-4  # m: contact points this far outside the pad area still count (clipped onto it)
_RNG_STREAM = 13  # the global camera uses 7, the wrist camera 11


# --------------------------------------------------------------------------- pad model (pure)


@dataclass(frozen=True)
class PadLayout:
    """Where the pad pixels lie on the fingers (pad coordinates: ``s`` along the finger from
    its root, ``c`` across it along G's z; metres)."""

    sides: tuple[str, ...]  # pads in image order, left to right
    s0: float  # pad start along the finger
    s1: float  # pad end
    half_width: float  # the pad spans c in [-half_width, half_width]
    rows: int
    cols: int  # per pad

    @staticmethod
    def from_config(cfg: SimTactileConfig, geometry: GripperGeometry) -> PadLayout:
        sides = ("left", "right") if cfg.fingers == "both" else (cfg.fingers,)
        length = geometry.finger_length
        if cfg.pad_start >= length:
            raise HalConfigError(
                f"hal.cameras.tactile.pad_start {cfg.pad_start} m must lie on the finger (length {length} m)"
            )
        s1 = length if cfg.pad_length is None else cfg.pad_start + cfg.pad_length
        if s1 > length + 1e-9:
            raise HalConfigError(
                f"hal.cameras.tactile pad from {cfg.pad_start} m over {cfg.pad_length} m runs past the "
                f"fingertip ({length} m); shorten pad_length or leave it null"
            )
        return PadLayout(
            sides=sides,
            s0=float(cfg.pad_start),
            s1=float(min(s1, length)),
            half_width=geometry.finger_width / 2,
            rows=cfg.height,
            cols=cfg.width // len(sides),
        )

    @property
    def width(self) -> int:
        return self.cols * len(self.sides)

    @property
    def row_pitch(self) -> float:
        return (self.s1 - self.s0) / self.rows

    @property
    def col_pitch(self) -> float:
        return 2 * self.half_width / self.cols

    def row_s(self) -> FloatArray:
        """``s`` of each pixel row's centre."""
        out: FloatArray = self.s0 + (np.arange(self.rows, dtype=np.float64) + 0.5) * self.row_pitch
        return out

    def col_c(self, side: str) -> FloatArray:
        """``c`` of each pixel column's centre of that side's pad (its camera looks at the pad
        from behind: the left pad's columns run along -z, the right pad's along +z)."""
        c: FloatArray = -self.half_width + (np.arange(self.cols, dtype=np.float64) + 0.5) * self.col_pitch
        out: FloatArray = c[::-1].copy() if side == "left" else c
        return out

    def pixel_of(self, side: str, s: float, c: float) -> tuple[float, float]:
        """(row, column) in the full image, fractional, of the pad point (s, c) of ``side``."""
        if side not in self.sides:
            raise ValueError(f"side {side!r} has no pad in this image; expected one of {self.sides}")
        row = (s - self.s0) / self.row_pitch - 0.5
        col = (c + self.half_width) / self.col_pitch - 0.5
        if side == "left":
            col = self.cols - 1 - col
        return row, col + self.sides.index(side) * self.cols


@dataclass(frozen=True)
class PadPatches:
    """Contact patches in pad coordinates, one row each (see the module docstring)."""

    pad: npt.NDArray[np.intp]  # index into PadLayout.sides
    s_lo: FloatArray
    s_hi: FloatArray
    c_lo: FloatArray
    c_hi: FloatArray
    force: FloatArray  # N, summed normal force of the patch

    @staticmethod
    def empty() -> PadPatches:
        z = np.zeros(0)
        return PadPatches(np.zeros(0, dtype=np.intp), z, z, z, z, z)

    @staticmethod
    def points(pad: npt.ArrayLike, s: npt.ArrayLike, c: npt.ArrayLike, force: npt.ArrayLike) -> PadPatches:
        """Point loads (zero-size patches)."""
        s_a = np.atleast_1d(np.asarray(s, dtype=np.float64))
        c_a = np.atleast_1d(np.asarray(c, dtype=np.float64))
        return PadPatches(
            np.atleast_1d(np.asarray(pad, dtype=np.intp)),
            s_a,
            s_a.copy(),
            c_a,
            c_a.copy(),
            np.atleast_1d(np.asarray(force, dtype=np.float64)),
        )

    def __len__(self) -> int:
        return int(self.force.shape[0])


def _profile(x: FloatArray, lo: FloatArray, hi: FloatArray, sigma: float) -> FloatArray:
    """(n, len(x)): a uniform density over [lo, hi] (unit integral) blurred by a Gaussian of
    ``sigma``; a zero-width interval is the Gaussian itself."""
    lo_, hi_ = lo[:, None], hi[:, None]
    w = hi_ - lo_
    box = (ndtr((x[None, :] - lo_) / sigma) - ndtr((x[None, :] - hi_) / sigma)) / np.maximum(w, 1e-12)
    mid = 0.5 * (lo_ + hi_)
    gauss = np.exp(-0.5 * ((x[None, :] - mid) / sigma) ** 2) / (math.sqrt(2 * math.pi) * sigma)
    out: FloatArray = np.where(w > 1e-3 * sigma, box, gauss)
    return out


def indentation(layout: PadLayout, patches: PadPatches, cfg: SimTactileConfig) -> Float32Array:
    """Gel indentation (m) of the whole image, (rows, width)."""
    out = np.zeros((layout.rows, layout.width), dtype=np.float32)
    if len(patches) == 0:
        return out
    sigma = cfg.footprint_sigma
    compliance = 2 * math.pi * sigma * sigma / cfg.stiffness  # m per Pa: point load F -> peak F / stiffness
    rows_s = layout.row_s()
    for i, side in enumerate(layout.sides):
        sel = np.flatnonzero((patches.pad == i) & (patches.force > 0))
        if sel.size == 0:
            continue
        ps = _profile(rows_s, patches.s_lo[sel], patches.s_hi[sel], sigma)  # (n, rows)
        pc = _profile(layout.col_c(side), patches.c_lo[sel], patches.c_hi[sel], sigma)  # (n, cols)
        raw = compliance * ((ps * patches.force[sel, None]).T @ pc)
        dmax = cfg.max_indentation
        out[:, i * layout.cols : (i + 1) * layout.cols] = dmax * -np.expm1(-raw / dmax)
    return out


def _lights() -> FloatArray:
    e = math.radians(LIGHT_ELEVATION_DEG)
    rows = [
        (math.cos(e) * math.cos(math.radians(a)), math.cos(e) * math.sin(math.radians(a)), math.sin(e))
        for a in LIGHT_AZIMUTH_DEG
    ]
    return np.asarray(rows, dtype=np.float64)  # (3 lights = R, G, B; xyz in image axes)


_LIGHTS = _lights()


def shade(layout: PadLayout, depth: Float32Array, cfg: SimTactileConfig) -> UInt8Array:
    """GelSight-like RGB of an indentation map: Lambert shading of the pressed gel by three
    coloured lights, minus the flat gel's response (a flat gel is exactly :data:`BACKGROUND`)."""
    h, w = depth.shape
    img = np.empty((h, w, 3), dtype=np.float64)
    img[:] = BACKGROUND
    if not np.any(depth > 0):
        return img.astype(np.uint8)
    for i in range(len(layout.sides)):
        sl = slice(i * layout.cols, (i + 1) * layout.cols)
        d = depth[:, sl].astype(np.float64)
        g_row, g_col = np.gradient(d, layout.row_pitch, layout.col_pitch)
        # the gel is pushed toward its camera by d: normal (-dd/dx, -dd/dy, 1) in image axes
        inv = 1.0 / np.sqrt(1.0 + g_col * g_col + g_row * g_row)
        dark = (DARKENING / cfg.max_indentation) * d
        for k, (lx, ly, lz) in enumerate(_LIGHTS):
            n_dot_l = (lz - lx * g_col - ly * g_row) * inv
            img[:, sl, k] += SHADING_GAIN * (n_dot_l - lz) - dark
    np.clip(np.rint(img), 0, 255, out=img)
    return img.astype(np.uint8)


def render_pad(layout: PadLayout, patches: PadPatches, cfg: SimTactileConfig) -> tuple[UInt8Array, Float32Array]:
    """Noise-free colour (rows, width, 3) uint8 and indentation (rows, width) float32 metres."""
    depth = indentation(layout, patches, cfg)
    return shade(layout, depth, cfg), depth


def pad_patches(world: SimWorld, layout: PadLayout, contacts: GripperContacts | None = None) -> PadPatches:
    """The contact patches on the pads now (call with ``world.lock`` held when the contacts and
    the link poses must come from the same physics step)."""
    g = world.geometry
    ll = g.link_length
    with world.lock:
        con = contacts if contacts is not None else world.gripper_contacts()
        if len(con) == 0:
            return PadPatches.empty()
        pad_of = np.full(world.model.ngeom, -1, dtype=np.intp)
        link_of = np.full(world.model.ngeom, -1, dtype=np.intp)
        for i, side in enumerate(layout.sides):
            pad_of[world.edge_geoms[side]] = i
            link_of[world.edge_geoms[side]] = np.arange(g.n_links)
        pad = pad_of[con.geom]
        keep = np.flatnonzero(pad >= 0)
        if keep.size == 0:
            return PadPatches.empty()
        geom = con.geom[keep]
        R = np.asarray(world.data.geom_xmat[geom], dtype=np.float64).reshape(-1, 3, 3)
        x = np.asarray(world.data.geom_xpos[geom], dtype=np.float64)
    local = np.einsum("nji,nj->ni", R, con.pos[keep] - x)  # R^T (p - x): the point in its link geom's frame
    s = link_of[geom] * ll + 0.5 * ll + local[:, 1]
    c = local[:, 2]
    inside = (
        (s >= layout.s0 - _AREA_TOL)
        & (s <= layout.s1 + _AREA_TOL)
        & (np.abs(c) <= layout.half_width + _AREA_TOL)
        & (con.normal_force[keep] > 0)
    )
    if not inside.any():
        return PadPatches.empty()
    s = np.clip(s[inside], layout.s0, layout.s1)
    c = np.clip(c[inside], -layout.half_width, layout.half_width)
    pad = pad[keep][inside]
    force = con.normal_force[keep][inside]
    ng = int(world.model.ngeom)
    key = (pad * ng + geom[inside]) * ng + con.other_geom[keep][inside]
    _, group = np.unique(key, return_inverse=True)
    group = group.reshape(-1)
    n = int(group.max()) + 1
    f = np.bincount(group, weights=force, minlength=n).astype(np.float64)
    s_lo, s_hi = np.full(n, np.inf), np.full(n, -np.inf)
    c_lo, c_hi = np.full(n, np.inf), np.full(n, -np.inf)
    np.minimum.at(s_lo, group, s)
    np.maximum.at(s_hi, group, s)
    np.minimum.at(c_lo, group, c)
    np.maximum.at(c_hi, group, c)
    pads = np.zeros(n, dtype=np.intp)
    pads[group] = pad
    return PadPatches(pads, s_lo, s_hi, c_lo, c_hi, f)


# --------------------------------------------------------------------------- device


class _PadRenderer(_FrameRenderer):
    """The tactile counterpart of the sim cameras' GL renderer: ``snapshot`` (world lock held)
    takes the pad contacts, ``render`` turns the last snapshot into an image. No GL context."""

    def __init__(self, world: SimWorld, layout: PadLayout, cfg: SimTactileConfig) -> None:
        self.world = world
        self.layout = layout
        self.tactile = cfg
        self.width, self.height = layout.width, layout.rows
        self.patches = PadPatches.empty()

    def snapshot(self) -> _Snapshot:
        w = self.world
        self.patches = pad_patches(w, self.layout)
        return _Snapshot(t_device=w.time, t_host=w.clock.now())

    def render(self) -> tuple[UInt8Array, Float32Array]:
        return render_pad(self.layout, self.patches, self.tactile)

    def segmentation(self) -> Int32Array:
        raise HalConfigError("the tactile pad renders no geom segmentation (it is not a view of the scene)")

    def close(self) -> None:
        self.patches = PadPatches.empty()


class TactileCamera(SimCamera):
    """A simulated visuo-tactile pad, read like any camera (role ``"tactile"``).

    It reuses :class:`SimCamera`'s frame grid, lockstep and real-time reads, drops, faults and
    read noise; what differs is the frame source (:class:`_PadRenderer`) and the noise model.
    """

    def __init__(self, name: str, cfg: SimTactileConfig, world: SimWorld) -> None:
        Camera.__init__(self, name)
        self.role = ROLE
        self.tactile = cfg
        # the frame-timing settings in the sim cameras' own terms (fps, drops, size, serial)
        self.cfg = SimCameraConfig(
            width=cfg.width, height=cfg.height, fps=cfg.fps, serial=cfg.serial, drop_probability=cfg.drop_probability
        )
        self.world = world
        self.layout = PadLayout.from_config(cfg, world.geometry)
        self.cam_id = -1  # not a MuJoCo camera
        self._serial = cfg.serial or f"sim-{ROLE}"
        self._period = 1.0 / cfg.fps
        self._eps = min(1e-3, 0.1 * self._period)
        self._intrinsics = self._pad_intrinsics()
        self._extrinsics = Extrinsics(parent=PARENT, matrix=self._pad_extrinsics())
        self._rng = np.random.default_rng([world.seed, _RNG_STREAM])
        world.add_reset_listener(self._on_reset)
        self._renderer = None
        self._rendering = False
        self._worker = None
        self._seq = 0
        self._dropped = 0
        self._grid_t0 = 0.0
        self._grid_k = 0
        self._last_images = None
        self._noise_bank = None
        self._latest = None
        self._last_read_seq = -1
        self._waiters = []
        self._wlock = threading.Lock()
        self._loop = None

    @classmethod
    def from_config(cls, name: str, cfg: SimCameraConfig | SimTactileConfig, ctx: BuildContext) -> Self:
        from hw.sim.world import world_from_context

        if not isinstance(cfg, SimTactileConfig):
            raise HalConfigError(f"the sim tactile pad needs a SimTactileConfig, got {type(cfg).__name__}")
        return cls(name, cfg, world_from_context(ctx))

    # ------------------------------------------------------------------ geometry
    def _pad_intrinsics(self) -> Intrinsics:
        lay = self.layout
        return Intrinsics(
            width=lay.width,
            height=lay.rows,
            fx=CAMERA_DISTANCE / lay.col_pitch,
            fy=CAMERA_DISTANCE / lay.row_pitch,
            cx=(lay.cols - 1) / 2,
            cy=(lay.rows - 1) / 2,
        )

    def _pad_extrinsics(self) -> FloatArray:
        """T_G_cam of the first pad's notional camera, gripper fully open."""
        side = self.layout.sides[0]
        sign = -1.0 if side == "left" else 1.0  # the pad's side of the gripper along G's x
        half_open = self.world.config.gripper.width_max / 2
        z_cam = np.array([-sign, 0.0, 0.0])  # looks through the gel toward the object
        y_cam = np.array([0.0, 1.0, 0.0])  # rows: root to tip
        x_cam = np.cross(y_cam, z_cam)
        out = np.eye(4)
        out[:3, 0], out[:3, 1], out[:3, 2] = x_cam, y_cam, z_cam
        out[:3, 3] = (sign * (half_open + CAMERA_DISTANCE), 0.5 * (self.layout.s0 + self.layout.s1), 0.0)
        return out

    # ------------------------------------------------------------------ contract
    def info(self) -> DeviceInfo:
        c = self.tactile
        return DeviceInfo(
            kind="camera",
            backend="sim",
            model="visuo-tactile pad (simulated)",
            serial=self._serial,
            extra={
                "role": ROLE,
                "resolution": f"{c.width}x{c.height}",
                "fps": f"{c.fps:g}",
                "fingers": c.fingers,
                "pad_mm": f"{1000 * (self.layout.s1 - self.layout.s0):.1f}x{2000 * self.layout.half_width:.1f}",
            },
        )

    def _on_reset(self, seed: int | None) -> None:
        super()._on_reset(seed)
        if seed is not None:
            self._rng = np.random.default_rng([seed, _RNG_STREAM])

    # ------------------------------------------------------------------ frames (worker thread)
    def _start_renderer(self) -> None:
        self._renderer = _PadRenderer(self.world, self.layout, self.tactile)
        self._grid_t0 = self.world.time  # frames are due from now on, every 1/fps
        self._grid_k = 0
        log.info("sim tactile pad ready", camera=self.name, serial=self._serial, sides=list(self.layout.sides))

    def _read_noise(self, color: UInt8Array) -> UInt8Array:
        out = super()._read_noise(color) if self.tactile.read_noise else color
        std = self.tactile.noise_std
        if std > 0:
            noisy = out.astype(np.float32) + self._rng.standard_normal(out.shape, dtype=np.float32) * np.float32(std)
            out = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return out

    def _depth_model(self, depth: Float32Array) -> Float32Array:
        return depth  # indentation: no range clipping, holes or depth noise
