"""Farthest-point sampling (FPS) of point clouds, in numpy.

3D Diffusion Policy crops its point clouds to the workspace and farthest-point samples them to
a fixed size (512 to 1024 points). FPS picks a seeded start point, then repeatedly the point
farthest from everything picked so far, so the sample covers the cloud evenly: its covering
radius (the largest distance from any input point to its nearest sample) is at most twice
that of the best possible ``k``-subset (Gonzalez 1985), and no two samples are closer than that
radius.

FPS is sequential (one pass over the candidates per picked point), so its cost in numpy is
``k`` times a few array operations over the candidates. Clouds larger than
``max(max_candidates, 2k)`` are first thinned on a voxel grid to about that many
representatives (one input point per occupied voxel: sparse regions keep all their points,
dense ones are thinned) and FPS runs on those. That costs some coverage (covering radius
~1.3x that of exact FPS on a 20k-point surface, still ~2x better than a random subset) and
makes 1024 samples of 20k points ~4x faster. ``max_candidates=None`` runs exact FPS on every
point. Distances use the first three columns (x, y, z); further columns (RGB) travel along.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

IndexArray = npt.NDArray[np.intp]

#: default size of the candidate set FPS runs on (clouds above it are voxel-thinned first)
MAX_CANDIDATES = 2048
_VOXEL_PASSES = 4
_DENSE_GRID_CELLS = 1 << 22  # voxel grids up to this size use a dense scatter instead of a sort


def _xyz(points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must have shape (n, 3) or (n, 3 + extra columns), got {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    if not np.all(np.isfinite(xyz)):
        raise ValueError("points contain NaN or infinite coordinates; drop invalid points before sampling")
    return xyz


def _first_per_voxel(q: npt.NDArray[np.int64]) -> IndexArray:
    """Index of the first point in each occupied voxel (``q``: integer voxel coordinates >= 0)."""
    dims = q.max(axis=0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    cells = int(dims[0] * dims[1] * dims[2])
    if cells <= _DENSE_GRID_CELLS:
        # scatter into a dense grid: writing in reverse order leaves each voxel's first point
        grid = np.full(cells, -1, dtype=np.intp)
        grid[key[::-1]] = np.arange(q.shape[0] - 1, -1, -1, dtype=np.intp)
        out: IndexArray = np.sort(grid[grid >= 0])
        return out
    _, first = np.unique(key, return_index=True)
    return np.sort(first).astype(np.intp)


def voxel_representatives(xyz: npt.NDArray[np.float64], target: int) -> IndexArray:
    """Indices (ascending) of one point per occupied voxel, the voxel size tuned so that about
    ``target`` voxels are occupied. Returns every index if the cloud has at most ``target`` points."""
    n = xyz.shape[0]
    if n <= target:
        return np.arange(n, dtype=np.intp)
    lo = xyz.min(axis=0)
    extent = np.maximum(xyz.max(axis=0) - lo, 1e-9)
    # first guess: the points cover a surface spanning the two largest extents of their box
    big = np.sort(extent)[-2:]
    size = float(np.sqrt(big[0] * big[1] / target))
    best: IndexArray | None = None
    for _ in range(_VOXEL_PASSES):
        reps = _first_per_voxel(np.floor((xyz - lo) / size).astype(np.int64))
        count = reps.shape[0]
        if best is None or abs(count - target) < abs(best.shape[0] - target):
            best = reps
        if target / 1.5 <= count <= target * 1.5:
            break
        size *= float(np.sqrt(count / target))  # occupied voxels of a surface scale with 1/size^2
    if best is None or best.shape[0] < target // 2:  # too clumped for a grid to help
        return np.arange(n, dtype=np.intp)
    return best


def _fps(xyz: npt.NDArray[np.float64], k: int, start: int) -> IndexArray:
    """Exact FPS over all rows of ``xyz``; ``k <= len(xyz)``."""
    n = xyz.shape[0]
    out = np.empty(k, dtype=np.intp)
    sq = np.einsum("ij,ij->i", xyz, xyz)
    # |x - p|^2 = [-2x, |x|^2, 1] . [p, 1, |p|^2]: one matrix-vector product per pick
    # (row vector) @ (5, n) is several times faster in numpy than (n, 5) @ (vector)
    lhs = np.ascontiguousarray(np.column_stack([-2.0 * xyz, sq, np.ones(n)]).T)
    rhs = np.column_stack([xyz, np.ones(n), sq])
    dist = np.full(n, np.inf)
    t = np.empty(n)
    cur = start
    for i in range(k):
        out[i] = cur
        if i == k - 1:
            break
        np.dot(rhs[cur], lhs, out=t)
        np.minimum(dist, t, out=dist)
        dist[cur] = -np.inf  # never pick a point twice, even among duplicates
        cur = int(dist.argmax())
    return out


def farthest_point_sampling(
    points: npt.ArrayLike,
    k: int,
    *,
    seed: int | np.random.Generator | None = 0,
    start: int | None = None,
    max_candidates: int | None = MAX_CANDIDATES,
) -> IndexArray:
    """Indices of ``min(k, n)`` distinct points of ``points`` (n, 3+), in FPS order.

    ``start``: index of the first sample; None draws it with ``seed`` (an int or a Generator).
    ``max_candidates``: voxel-thin larger clouds to about this many candidates first (None:
    exact FPS on all points; the first sample is then always ``start``).
    """
    xyz = _xyz(points)
    n = xyz.shape[0]
    if n == 0:
        raise ValueError("cannot sample an empty point cloud")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if start is not None and not 0 <= start < n:
        raise ValueError(f"start index {start} is outside the cloud of {n} points")
    if max_candidates is not None and max_candidates < 1:
        raise ValueError(f"max_candidates must be >= 1 or None, got {max_candidates}")
    k = min(k, n)
    cand: IndexArray | None = None
    target = max(max_candidates, 2 * k) if max_candidates is not None else n
    if n > target:
        reps = voxel_representatives(xyz, target)
        if k <= reps.shape[0] < n:
            cand = reps
    if start is None:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        first = int(rng.integers(n))
    else:
        first = start
    if cand is None:
        return _fps(xyz, k, first)
    # start from the candidate nearest to the chosen first point
    local_start = int(np.argmin(np.einsum("ij,ij->i", xyz[cand] - xyz[first], xyz[cand] - xyz[first])))
    picked: IndexArray = cand[_fps(xyz[cand], k, local_start)]
    return picked


def sample_cloud(
    points: npt.ArrayLike,
    k: int,
    *,
    seed: int | np.random.Generator | None = 0,
    max_candidates: int | None = MAX_CANDIDATES,
) -> npt.NDArray[np.float32]:
    """Exactly ``k`` rows of ``points`` (n, d) chosen by FPS, as float32 (k, d).

    A cloud with fewer than ``k`` points is repeated in FPS order to fill ``k`` rows; an empty
    cloud gives ``k`` rows of zeros (both keep a dataset's fixed shape; callers count them).
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must have shape (n, 3) or (n, 3 + extra columns), got {arr.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if arr.shape[0] == 0:
        return np.zeros((k, arr.shape[1]), dtype=np.float32)
    idx = farthest_point_sampling(arr, k, seed=seed, max_candidates=max_candidates)
    if idx.shape[0] < k:
        idx = np.resize(idx, k)
    out: npt.NDArray[np.float32] = arr[idx].astype(np.float32)
    return out


def covering_radius(points: npt.ArrayLike, sample: npt.ArrayLike, block: int = 4096) -> float:
    """Largest distance from any point to its nearest sample point (xyz); the quality FPS optimises."""
    xyz = _xyz(points)
    s = _xyz(sample)
    if s.shape[0] == 0:
        raise ValueError("the sample is empty")
    worst = 0.0
    s_sq = np.einsum("ij,ij->i", s, s)
    for i in range(0, xyz.shape[0], block):
        x = xyz[i : i + block]
        d2 = np.einsum("ij,ij->i", x, x)[:, None] - 2.0 * x @ s.T + s_sq[None, :]
        worst = max(worst, float(np.sqrt(max(0.0, float(d2.min(axis=1).max())))))
    return worst
