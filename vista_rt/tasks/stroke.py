"""Ink on paper and the paper's stroke metrics (Calligraphy Writing).

The paper image is a ``uint8`` array, 0 = blank and 255 = ink, at ``resolution`` metres per
pixel; column ``u`` runs along world +x and row ``v`` along world -y (row 0 is the far edge of
the sheet, as the global camera sees it).

Ink model (:class:`InkModel`): while the bristle tip touches the paper, every deposition
sample stamps a disc of the contact width at the tip, joined to the previous sample by a
tapered band (a capsule), so the stroke has no gaps at any writing speed. The contact width
grows with the tuft's compression ``c`` (deeper pressing splays the bristles)::

    w(c) = w_tip + (w_full - w_tip) * min(1, c / c_full)

A light touch (``c < dry_fraction * c_full``) leaves a broken, "dry-brush" trace: a sample
inks with probability ``c / (dry_fraction * c_full)``. Bristle texture is a slowly varying
multiplicative width jitter; pressing past ``splay_fraction * c_full`` adds a width jitter
and a lateral scatter that grow to ``splay_jitter`` at ``c_full`` (ragged, splayed edges).

Metrics (:func:`measure_stroke`), all on the binary ink mask:

* ``lcr``: area of the largest 8-connected ink component / total ink area
  (``cv2.connectedComponentsWithStats``);
* ``solidity``: ink area / convex-hull area, with both areas counted in pixels: the hull of
  every ink pixel (``cv2.convexHull``) is rasterised with ``cv2.fillConvexPoly`` and its pixels
  counted. This is skimage's ``regionprops(...).solidity`` definition (``area /
  area_convex``), taken over all ink. It is NOT ``cv2.contourArea`` of contour and hull: those
  are polygon areas through pixel centres, which miss about half a pixel along every edge, so
  on strokes a few pixels wide they disagree with the pixel count and can exceed 1;
* ``sqi = sqrt(lcr * solidity)`` (the paper's Stroke Quality Index);
* ``length_mm``: the long side of the minimum-area rectangle around all ink
  (``cv2.minAreaRect`` of the pixel centres, plus one pixel), ``width_mm``: ink area / length
  (the mean width). A dot is short whatever its SQI; writing success checks the length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

UInt8Image = npt.NDArray[np.uint8]

INK = 255
_SHIFT = 4  # cv2 fixed-point bits for sub-pixel coordinates
_SCALE = float(1 << _SHIFT)


@dataclass(frozen=True, slots=True)
class StrokeMetrics:
    """Stroke measurements of one paper image (areas in mm², lengths in mm)."""

    ink_area_mm2: float
    length_mm: float
    width_mm: float
    lcr: float
    solidity: float
    sqi: float
    n_components: int

    def as_dict(self) -> dict[str, float]:
        return {
            "ink_area_mm2": self.ink_area_mm2,
            "stroke_length_mm": self.length_mm,
            "stroke_width_mm": self.width_mm,
            "lcr": self.lcr,
            "solidity": self.solidity,
            "sqi": self.sqi,
            "n_components": float(self.n_components),
        }


EMPTY_METRICS = StrokeMetrics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)


def _as_mask(image: npt.ArrayLike) -> UInt8Image:
    arr = np.asarray(image)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"paper image must be a 2-D (H, W) array, got shape {arr.shape}")
    out: UInt8Image = (arr > 0).astype(np.uint8)
    return out


def largest_component_ratio(mask: UInt8Image) -> tuple[float, int]:
    """LCR and the number of 8-connected components of a 0/1 mask (0, 0 without ink)."""
    total = int(mask.sum())
    if total == 0:
        return 0.0, 0
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    return float(areas.max()) / total, int(n - 1)


def solidity(mask: UInt8Image) -> float:
    """Ink pixels / pixels of the filled convex hull of all ink (0 without ink)."""
    total = int(mask.sum())
    if total == 0:
        return 0.0
    pts = cv2.findNonZero(mask)
    hull = cv2.convexHull(pts)
    filled = np.zeros_like(mask)
    cv2.fillConvexPoly(filled, hull, 1)
    hull_px = int(np.count_nonzero(filled | mask))
    return total / hull_px


def measure_stroke(image: npt.ArrayLike, resolution_m: float) -> StrokeMetrics:
    """Every stroke metric of a paper image (ink where the image is > 0)."""
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution_m must be a positive number of metres per pixel, got {resolution_m!r}")
    mask = _as_mask(image)
    total = int(mask.sum())
    if total == 0:
        return EMPTY_METRICS
    mm = resolution_m * 1000.0
    lcr, n = largest_component_ratio(mask)
    sol = solidity(mask)
    pts = cv2.findNonZero(mask)
    (_, _), (rw, rh), _ = cv2.minAreaRect(pts)
    length_px = max(rw, rh) + 1.0
    area_mm2 = total * mm * mm
    length = length_px * mm
    return StrokeMetrics(
        ink_area_mm2=area_mm2,
        length_mm=length,
        width_mm=area_mm2 / length,
        lcr=lcr,
        solidity=sol,
        sqi=math.sqrt(lcr * sol),
        n_components=n,
    )


# ---------------------------------------------------------------------------- paper


@dataclass(frozen=True, slots=True)
class PaperGeometry:
    """The sheet: centre (world x, y), half sizes and image resolution (metres)."""

    center_xy: tuple[float, float]
    half_xy: tuple[float, float]
    resolution: float = 0.0005

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the paper image."""
        return (
            round(2 * self.half_xy[1] / self.resolution),
            round(2 * self.half_xy[0] / self.resolution),
        )

    def to_pixel(self, x: float, y: float) -> tuple[float, float]:
        """Continuous (u, v) pixel coordinates of a world point (pixel centres at integers)."""
        u = (x - (self.center_xy[0] - self.half_xy[0])) / self.resolution - 0.5
        v = ((self.center_xy[1] + self.half_xy[1]) - y) / self.resolution - 0.5
        return u, v


def _draw_radius(width: float, resolution: float) -> float:
    """Pixel radius to draw so that the rasterised shape is ``width`` wide: OpenCV fills every
    pixel whose centre lies on or inside the outline, which adds one pixel across."""
    return max(0.5 * width / resolution - 0.5, 0.0)


class PaperImage:
    """The ink mask of the sheet, with capsule stamping in sub-pixel precision."""

    def __init__(self, geometry: PaperGeometry) -> None:
        self.geometry = geometry
        self.ink: UInt8Image = np.zeros(geometry.shape, dtype=np.uint8)
        self.version = 0  # bumped by every stamp
        self._dirty: list[int] | None = None  # [u0, v0, u1, v1) changed since take_dirty()

    def clear(self) -> None:
        self.ink[:] = 0
        self.version += 1
        h, w = self.ink.shape
        self._dirty = [0, 0, w, h]

    def take_dirty(self) -> tuple[int, int, int, int] | None:
        """The pixel box ``(u0, v0, u1, v1)`` (end exclusive) inked since the last call."""
        box, self._dirty = self._dirty, None
        return None if box is None else (box[0], box[1], box[2], box[3])

    def _mark(self, us: tuple[float, ...], vs: tuple[float, ...], r: float) -> None:
        h, w = self.ink.shape
        u0, u1 = max(0, int(min(us) - r) - 1), min(w, int(max(us) + r) + 2)
        v0, v1 = max(0, int(min(vs) - r) - 1), min(h, int(max(vs) + r) + 2)
        if u1 <= u0 or v1 <= v0:
            return
        d = self._dirty
        if d is None:
            self._dirty = [u0, v0, u1, v1]
        else:
            d[0], d[1], d[2], d[3] = min(d[0], u0), min(d[1], v0), max(d[2], u1), max(d[3], v1)

    def stamp(self, p1: tuple[float, float], w1: float, p0: tuple[float, float] | None = None, w0: float = 0.0) -> None:
        """Ink a disc of diameter ``w1`` (m) at world point ``p1``, joined by a tapered band to
        the disc of diameter ``w0`` at ``p0`` when ``p0`` is given."""
        g = self.geometry
        u1, v1 = g.to_pixel(*p1)
        r1 = _draw_radius(w1, g.resolution)
        c1 = (round(u1 * _SCALE), round(v1 * _SCALE))
        cv2.circle(self.ink, c1, round(r1 * _SCALE), INK, -1, cv2.LINE_8, _SHIFT)
        if p0 is None:
            self._mark((u1,), (v1,), r1)
        else:
            u0, v0 = g.to_pixel(*p0)
            r0 = _draw_radius(w0, g.resolution)
            du, dv = u1 - u0, v1 - v0
            n = math.hypot(du, dv)
            if n > 1e-9:
                nu, nv = -dv / n, du / n  # unit normal of the segment
                quad = np.array(
                    [
                        (u0 + nu * r0, v0 + nv * r0),
                        (u1 + nu * r1, v1 + nv * r1),
                        (u1 - nu * r1, v1 - nv * r1),
                        (u0 - nu * r0, v0 - nv * r0),
                    ]
                )
                cv2.fillConvexPoly(self.ink, np.round(quad * _SCALE).astype(np.int32), INK, cv2.LINE_8, _SHIFT)
            self._mark((u0, u1), (v0, v1), max(r0, r1))
        self.version += 1

    def metrics(self) -> StrokeMetrics:
        return measure_stroke(self.ink, self.geometry.resolution)


# ---------------------------------------------------------------------------- ink model


@dataclass(frozen=True, slots=True)
class InkParams:
    """How the tuft's compression turns into a trace (lengths in metres)."""

    w_tip: float  # contact width when the tip just touches
    w_full: float  # contact width of the fully splayed tuft
    c_full: float  # compression at which the width reaches w_full
    dry_fraction: float = 0.08  # below dry_fraction * c_full the trace breaks up
    splay_fraction: float = 0.9  # above splay_fraction * c_full the edges turn ragged
    jitter: float = 0.05  # relative width jitter of bristle texture (std)
    jitter_corr: float = 0.85  # AR(1) coefficient of the jitter per sample
    splay_jitter: float = 0.35  # relative width jitter when splayed (std)

    def __post_init__(self) -> None:
        for name in ("w_tip", "w_full", "c_full"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"InkParams.{name} must be a positive length in metres, got {v!r}")
        if self.w_full < self.w_tip:
            raise ValueError(f"InkParams.w_full ({self.w_full}) must be >= w_tip ({self.w_tip})")


class InkModel:
    """Turns tip samples (position, compression, in contact) into ink on a :class:`PaperImage`."""

    def __init__(self, params: InkParams, paper: PaperImage, rng: np.random.Generator) -> None:
        self.params = params
        self.paper = paper
        self.rng = rng
        self._prev: tuple[tuple[float, float], float] | None = None
        self._jit = 0.0
        self.samples = 0  # samples that inked

    def reset(self, params: InkParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self._prev = None
        self._jit = 0.0
        self.samples = 0
        self.paper.clear()

    def width(self, compression: float) -> float:
        """Nominal contact width (m) at a tuft compression (m), without jitter."""
        p = self.params
        frac = min(1.0, max(0.0, compression) / p.c_full)
        return p.w_tip + (p.w_full - p.w_tip) * frac

    def lift(self) -> None:
        """The tip left the paper: the next contact starts a new segment."""
        self._prev = None

    def sample(self, x: float, y: float, compression: float) -> None:
        """The tip touches the paper at world (x, y) with this compression (m)."""
        p = self.params
        dry = p.dry_fraction * p.c_full
        if compression < dry and self.rng.random() >= max(compression, 0.0) / dry:
            self._prev = None  # a dry skip breaks the band
            return
        a = p.jitter_corr
        self._jit = a * self._jit + math.sqrt(1.0 - a * a) * float(self.rng.standard_normal())
        scale = 1.0 + p.jitter * self._jit
        pos = (x, y)
        splay = (compression - p.splay_fraction * p.c_full) / ((1.0 - p.splay_fraction) * p.c_full)
        if splay > 0.0:  # past the splay limit the bristles fan out, the more the deeper
            amount = p.splay_jitter * min(splay, 1.0)
            scale *= 1.0 + amount * float(self.rng.standard_normal())
            off = amount * self.width(compression) * self.rng.standard_normal(2)
            pos = (x + float(off[0]), y + float(off[1]))
        w = max(self.width(compression) * max(scale, 0.2), 0.5 * p.w_tip)
        if self._prev is None:
            self.paper.stamp(pos, w)
        else:
            self.paper.stamp(pos, w, self._prev[0], self._prev[1])
        self._prev = (pos, w)
        self.samples += 1
