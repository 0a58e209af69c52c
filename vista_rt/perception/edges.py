"""Edge post-processing: from per-class masks and aligned depth to smooth finger edges in G.

Steps (paper, "Physics-Aware Encoding Engine"):

1. :func:`clean_mask` -- morphological opening, then connected components below an area
   threshold are dropped (speckle from the network, fragments of occluders).
2. :func:`finger_profile` -- the cleaned pixels of one finger are back-projected into the
   gripper-root frame G and binned along the finger axis ``y``. Each finger's segmented
   "anterior inner edge" strip shows two faces to the wrist camera: the inner contact face
   (normal along ±x) and the narrow top face (normal +z). Per bin the contact-face line is
   recovered robustly: the contact face is the ``x`` most of the points below the top face
   share, the top face the ``z`` most of the points behind the contact face share (stray
   pixels beyond either are ignored; a bin without both faces has no estimate); ``x`` is the
   median ``x`` of the contact-face points, ``z`` the median ``z`` of the top-face points
   minus the finger's half height (the line sits mid-height on the contact face, like the
   simulator's ground truth).
3. :class:`EdgeSpline` -- ``x(s)`` and ``z(s)`` over normalised arc length ``s = y / L`` are
   fitted by least-squares cubic B-splines on a FIXED clamped knot vector
   with a small second-difference penalty (a P-spline), so every edge is the same small
   coefficient vector and fractured masks (missing bins, empty knot spans, where plain
   ``make_lsq_spline`` becomes singular) still give a continuous profile. The curve is used
   only over the observed span of ``s``; beyond it the samples are "unknown" (NaN), which
   :func:`vista_rt.perception.vdf.fill_missing` completes by holding the end values.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.interpolate import BSpline

from hw.types import FloatArray

BoolArray = npt.NDArray[np.bool_]


def clean_mask(mask: BoolArray, open_px: int = 3, min_area: int = 12) -> BoolArray:
    """Opening with a ``open_px`` square, then drop 8-connected components under ``min_area`` px."""
    if mask.ndim != 2:
        raise ValueError(f"mask must be a 2-D boolean image, got shape {mask.shape}")
    m: np.ndarray = mask.astype(np.uint8)
    if open_px > 1:
        m = np.asarray(cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((open_px, open_px), np.uint8)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        out: BoolArray = m.astype(bool)
        return out
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    kept: BoolArray = keep[labels]
    return kept


def count_components(mask: BoolArray) -> int:
    n, _ = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return int(n) - 1


@dataclass(frozen=True, slots=True)
class FingerShape:
    """What post-processing must know about a finger (from the gripper's geometry or calibration).

    ``length``: root-to-tip length of the contact edge (m, along G's y); ``half_height``: half
    the finger's extent along z (the contact line is mid-height, the top face at
    ``+half_height``); ``face_tol``: how far (m) a point may sit from a face and still count
    as on it.
    """

    length: float = 0.08
    half_height: float = 0.011
    face_tol: float = 0.0012

    def __post_init__(self) -> None:
        if not (self.length > 0 and self.half_height > 0 and self.face_tol > 0):
            raise ValueError(f"finger shape needs positive length, half_height and face_tol, got {self}")


@dataclass(frozen=True, slots=True)
class Profile:
    """Per-bin edge estimates of one finger: bin centres ``s`` (normalised), ``x``, ``z`` (m,
    NaN where a bin has too few points) and the number of points per bin."""

    s: FloatArray
    x: FloatArray
    z: FloatArray
    count: npt.NDArray[np.int64]

    @property
    def coverage(self) -> float:
        """Fraction of bins with an estimate."""
        return float(np.mean(np.isfinite(self.x) & np.isfinite(self.z)))


def finger_profile(
    points: FloatArray, side: str, shape: FloatArray | FingerShape, n_bins: int = 24, min_points: int = 3
) -> Profile:
    """Robust per-bin contact-line estimates from one finger's points ``(P, 3)`` in G.

    ``side`` is ``"left"`` (contact face looks along +x) or ``"right"`` (along -x).
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    if not isinstance(shape, FingerShape):
        raise ValueError("shape must be a FingerShape")
    s_edges = np.linspace(0.0, 1.0, n_bins + 1)
    centres = 0.5 * (s_edges[:-1] + s_edges[1:])
    x_out = np.full(n_bins, np.nan)
    z_out = np.full(n_bins, np.nan)
    counts = np.zeros(n_bins, dtype=np.int64)
    if points.shape[0] == 0:
        return Profile(centres, x_out, z_out, counts)
    s = points[:, 1] / shape.length
    inside = (s >= 0.0) & (s < 1.0)
    pts = points[inside]
    b = np.minimum((s[inside] * n_bins).astype(np.int64), n_bins - 1)
    order = np.argsort(b, kind="stable")
    pts, b = pts[order], b[order]
    starts = np.searchsorted(b, np.arange(n_bins + 1))
    sign = 1.0 if side == "left" else -1.0  # contact face normal along +x (left) / -x (right)
    tol = shape.face_tol
    for i in range(n_bins):
        p = pts[starts[i] : starts[i + 1]]
        counts[i] = p.shape[0]
        if p.shape[0] < min_points:
            continue
        xs = sign * p[:, 0]  # larger = closer to the contact face
        zs = p[:, 2]
        need = max(min_points, p.shape[0] // 5)
        # 1. a first top-face height: the height most points share (the flat top face)
        z0 = _densest(zs, tol)
        # 2. the contact face: the x most of the points below the top face share
        below = zs < z0 - tol
        if int(below.sum()) < need:
            continue  # the contact face is hidden here (e.g. behind the object): no estimate
        x_face = _densest(xs[below], tol)
        # 3. the top face proper, behind the contact face; without one (the tip seen end-on, a
        #    vertical face) the height is unknown, and so is this bin
        top = xs < x_face - tol
        if int(top.sum()) < 2:
            continue
        z_top = _densest(zs[top], tol)
        plateau = top & (np.abs(zs - z_top) <= tol)
        xp = xs[plateau]
        if float(xp.max() - xp.min()) < 0.5 * tol:
            continue
        z_top = _median(zs[plateau])
        face = (zs < z_top - tol) & (np.abs(xs - x_face) <= 2.0 * tol)
        if int(face.sum()) < need:
            continue
        x_face = _median(xs[face])
        x_out[i] = sign * x_face
        z_out[i] = z_top - shape.half_height
    return Profile(centres, x_out, z_out, counts)


def _densest(v: FloatArray, tol: float) -> float:
    """The value with the most values within ``tol`` of it (ties: the largest), refined to the
    median of those values. A finger's faces are dense lines in the strip -- the contact face
    in ``x``, the flat top face in ``z`` -- while stray pixels beyond them (the object or
    background mislabelled as finger, the tip's end face) are few; an upper percentile, as
    used before, followed the strays and moved the edge by up to millimetres."""
    w = np.sort(v)
    hi = np.searchsorted(w, w + tol, side="right")
    lo = np.searchsorted(w, w - tol, side="left")
    cnt = hi - lo
    best = int(w.size - 1 - np.argmax(cnt[::-1]))  # the last (largest) of the densest
    return _median_sorted(w[int(lo[best]) : int(hi[best])])  # the values within tol of it


def _median(v: FloatArray) -> float:
    """``np.median`` for the few points of one bin, without its per-call overhead."""
    return _median_sorted(np.sort(v))


def _median_sorted(w: FloatArray) -> float:
    n = w.size
    return float(0.5 * (w[(n - 1) // 2] + w[n // 2]))


def clamped_knots(n_interior: int, degree: int = 3) -> FloatArray:
    """Clamped knot vector on [0, 1] with ``n_interior`` equally spaced interior knots."""
    inner = np.linspace(0.0, 1.0, n_interior + 2)[1:-1]
    out: FloatArray = np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])
    return out


class EdgeSpline:
    """Fixed-size B-spline edge model ``(x(s), z(s))``, ``s`` in [0, 1] (normalised arc length)."""

    def __init__(self, n_interior: int = 4, degree: int = 3, smoothing: float = 1e-3) -> None:
        if n_interior < 0 or degree < 1 or smoothing <= 0:
            raise ValueError(
                f"need n_interior >= 0, degree >= 1 and smoothing > 0, got {n_interior}, {degree}, {smoothing}"
            )
        self.degree = degree
        self.smoothing = smoothing
        self.knots = clamped_knots(n_interior, degree)
        self.n_coef = self.knots.size - degree - 1
        d2 = np.diff(np.eye(self.n_coef), n=2, axis=0)
        self._penalty: FloatArray = d2.T @ d2

    def fit(self, s: FloatArray, values: FloatArray, weights: FloatArray | None = None) -> FloatArray | None:
        """Coefficients ``(n_coef, C)`` fitting ``values (M, C)`` at ``s (M,)``; NaN rows are
        ignored. None when fewer than 2 distinct samples remain.

        Least squares on the fixed basis with a small second-difference penalty on the
        coefficients (a P-spline): where a fractured mask leaves knot spans without data the
        normal equations stay well posed and the curve continues smoothly across the gap.
        """
        ok = np.isfinite(s) & np.all(np.isfinite(values), axis=1)
        if weights is not None:
            ok &= np.isfinite(weights) & (weights > 0)
        s_ok, v_ok = s[ok], values[ok]
        if s_ok.size < 2 or np.ptp(s_ok) <= 0:
            return None
        w = np.ones_like(s_ok) if weights is None else weights[ok] / float(np.max(weights[ok]))
        A = BSpline.design_matrix(np.clip(s_ok, 0.0, 1.0), self.knots, self.degree).toarray()
        AtW = A.T * w
        lhs = AtW @ A + self.smoothing * float(np.sum(w)) * self._penalty
        rhs = AtW @ v_ok
        coef: FloatArray = np.linalg.solve(lhs, rhs)
        return coef

    def evaluate(self, coef: FloatArray, s: FloatArray) -> FloatArray:
        """Values ``(len(s), C)`` of the spline with coefficients ``coef`` at ``s``."""
        out: FloatArray = BSpline(self.knots, coef, self.degree, extrapolate=False)(np.clip(s, 0.0, 1.0))
        return out
