"""Visual Deformation Field sampling (paper, "Physics-Aware Encoding Engine").

Everything is in the gripper-root frame G (:mod:`hw.types`): +x from the left finger towards
the right finger (closing axis), +y along the fingers from root to tip, +z = x × y.

For each finger, ``N`` longitudinal positions ``y_i`` are spaced equally between the root and
the tip of that finger's rest (undeformed) edge. The deformed edge and the rest edge are both
resampled at ``y_i`` -- ``x(y)`` and ``z(y)`` by linear interpolation over the points sorted
by ``y``, holding the end values outside an edge's ``y`` range -- and the displacement is

    d_i = [x_L - x_L,rest, z_L - z_L,rest, x_R - x_R,rest, z_R - z_R,rest]   (metres)

The ``y`` coordinate is implied by the index ``i``, as in the paper. :func:`fill_missing` is
the paper's depth completion: an independent 1-D linear interpolation along each feature
column over missing (NaN) entries.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from hw.types import Float32Array, FloatArray


def _edge(points: npt.ArrayLike, what: str, *, finite: bool) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
        raise ValueError(f"{what} edge must be an (M, 3) array of points with M >= 2, got shape {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} edge contains NaN or infinite coordinates")
    return arr


def _resample_xz(edge: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``x(y)`` and ``z(y)`` of an edge at ``y``; NaN where the edge has no usable point.

    Points whose ``y`` is not finite are ignored; NaN ``x``/``z`` values stay NaN locally so
    that :func:`fill_missing` can complete them.
    """
    ok = np.isfinite(edge[:, 1])
    pts = edge[ok]
    if pts.shape[0] == 0:
        nan = np.full(y.shape, np.nan)
        return nan, nan.copy()
    order = np.argsort(pts[:, 1], kind="stable")
    ys, xs, zs = pts[order, 1], pts[order, 0], pts[order, 2]
    return np.interp(y, ys, xs), np.interp(y, ys, zs)


def sample_points(rest: FloatArray, n_points: int) -> FloatArray:
    """The ``n_points`` longitudinal positions between the rest edge's root and tip."""
    return np.linspace(rest[0, 1], rest[-1, 1], n_points)


def sample_vdf(
    left: npt.ArrayLike,
    right: npt.ArrayLike,
    left_rest: npt.ArrayLike,
    right_rest: npt.ArrayLike,
    n_points: int,
) -> Float32Array:
    """The VDF ``(n_points, 4)`` float32 from deformed and rest edges ``(M, 3)`` in frame G.

    Rest edges must be finite and ordered root to tip. Deformed edges may contain NaN (holes
    in depth); affected entries are NaN in the result -- pass it through :func:`fill_missing`.
    """
    if int(n_points) != n_points or n_points < 2:
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
    n = int(n_points)
    out = np.empty((n, 4), dtype=np.float64)
    for col, (deformed, rest, what) in enumerate(((left, left_rest, "left"), (right, right_rest, "right"))):
        rest_arr = _edge(rest, f"{what} rest", finite=True)
        def_arr = _edge(deformed, what, finite=False)
        y = sample_points(rest_arr, n)
        x_d, z_d = _resample_xz(def_arr, y)
        x_r, z_r = _resample_xz(rest_arr, y)
        out[:, 2 * col] = x_d - x_r
        out[:, 2 * col + 1] = z_d - z_r
    return out.astype(np.float32)


def fill_missing(vdf: npt.ArrayLike) -> Float32Array:
    """Fill NaN/inf entries of each column by linear interpolation over the sample index.

    Values before the first (after the last) valid entry take that entry's value; a column
    with no valid entry becomes 0 (no deformation). Returns a new float32 ``(N, C)`` array.
    """
    arr = np.array(vdf, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1:
        raise ValueError(f"VDF must be a 2-D (N, C) array with N >= 1, got shape {arr.shape}")
    idx = np.arange(arr.shape[0], dtype=np.float64)
    for c in range(arr.shape[1]):
        col = arr[:, c]
        good = np.isfinite(col)
        if good.all():
            continue
        if not good.any():
            col[:] = 0.0
            continue
        col[~good] = np.interp(idx[~good], idx[good], col[good])
    return arr.astype(np.float32)
