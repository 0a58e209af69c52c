"""Vision perception: the paper's Physics-Aware Encoding Engine behind the Perception protocol.

Per wrist frame: segmentation network (:mod:`.segnet`) -> streaming tracker with quality
gates (:mod:`.tracker`) -> opening, area filtering and robust per-bin edge estimates of each
finger from the aligned depth back-projected into the gripper-root frame G, B-spline fit on
a fixed knot vector (:mod:`.edges`) -> N equidistant samples along the finger axis relative to
the undeformed edge at the measured width (:func:`.vdf.sample_vdf`), 1-D depth completion
(:func:`.vdf.fill_missing`), minus the calibrated rest bias -> Energy Aggregation Denoising
(:class:`.energy.EnergyGate`). While the tracker is not in TRACK the confidence decays.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt
import structlog
import torch

from hw.types import Float32Array, FloatArray, GripperState, RGBDFrame
from vista_rt.config import EnergyConfig
from vista_rt.perception.base import PerceptionOutput
from vista_rt.perception.edges import EdgeSpline, FingerShape, Profile, finger_profile
from vista_rt.perception.energy import EnergyGate
from vista_rt.perception.segnet import DEPTH_RANGE_M, INPUT_HW, SegNet
from vista_rt.perception.tracker import EdgeTracker, FingerQuality, Segmented, TrackerGates, TrackState
from vista_rt.perception.vdf import fill_missing, sample_vdf
from vista_rt.perception.weights import DEFAULT_WEIGHTS, load_weights

if TYPE_CHECKING:
    from hw.interfaces import Hal
    from vista_rt.config import Config

log = structlog.get_logger(__name__)


@dataclass(frozen=True, slots=True)
class RestBias:
    """Measured VDF of the free (non-contact) fingers as a function of width: ``bias[j]`` is
    the ``(N, 4)`` field seen at ``widths[j]`` (recorded by ``calibrate-noise-floor``), removed
    from every VDF so that the undeformed edge reads zero on the real camera too."""

    widths: FloatArray  # (W,) increasing, m
    bias: FloatArray  # (W, N, 4), m

    def at(self, width: float) -> FloatArray:
        w = self.widths
        if w.size == 1:
            out0: FloatArray = self.bias[0]
            return out0
        j = int(np.clip(np.searchsorted(w, width) - 1, 0, w.size - 2))
        a = float(np.clip((width - w[j]) / max(w[j + 1] - w[j], 1e-9), 0.0, 1.0))
        out: FloatArray = (1 - a) * self.bias[j] + a * self.bias[j + 1]
        return out


class WidthHistory:
    """The last few gripper states, to read the opening at a camera frame's capture time.

    The rest edges are placed at the opening the fingers had when the frame was exposed, not
    at the (usually newer) gripper state of this tick: while closing at 25 mm/s one tick of
    camera lag would otherwise read as 0.6 mm of deformation per finger. Between two states
    the width is interpolated linearly; after the newest one it is extrapolated with that
    state's measured speed (at most ``max_extrapolate_s``); before the oldest one it is held.
    Fixed size (``capacity`` states).
    """

    def __init__(self, capacity: int = 8, max_extrapolate_s: float = 0.1) -> None:
        if capacity < 1 or max_extrapolate_s < 0:
            raise ValueError(f"need capacity >= 1 and max_extrapolate_s >= 0, got {capacity}, {max_extrapolate_s}")
        self._states: deque[GripperState] = deque(maxlen=capacity)
        self.max_extrapolate_s = max_extrapolate_s

    def clear(self) -> None:
        self._states.clear()

    def add(self, state: GripperState) -> None:
        if self._states and state.t_host < self._states[-1].t_host:
            self._states.clear()  # time went backwards (a new episode without reset): start over
        if self._states and state.t_host == self._states[-1].t_host:
            self._states[-1] = state
        else:
            self._states.append(state)

    def at(self, t: float) -> float:
        """The opening (m) at host time ``t``."""
        if not self._states:
            raise ValueError("no gripper state yet")
        last = self._states[-1]
        if not math.isfinite(t) or t >= last.t_host:
            dt = min(t - last.t_host, self.max_extrapolate_s) if math.isfinite(t) else 0.0
            return float(last.width + last.speed * dt)
        first = self._states[0]
        if t <= first.t_host:
            return float(first.width)
        ts = [s.t_host for s in self._states]
        j = bisect.bisect_right(ts, t)
        a, b = self._states[j - 1], self._states[j]
        f = (t - a.t_host) / (b.t_host - a.t_host)
        return float(a.width + f * (b.width - a.width))


@dataclass(frozen=True, slots=True)
class FrameDiagnostics:
    """Intermediate results of the last frame (for tools and tests)."""

    state: TrackState
    masks: np.ndarray  # (2, h, w) bool
    coverage: tuple[float, float]
    profiles: tuple[Profile, Profile] | None


class VisionPerception:
    """:class:`vista_rt.perception.base.Perception` from the wrist RGB-D camera."""

    name = "vision"

    def __init__(
        self,
        model: SegNet,
        K: FloatArray,
        T_G_cam: FloatArray,
        n_points: int,
        energy: EnergyConfig,
        shape: FingerShape | None = None,
        gates: TrackerGates | None = None,
        rest_bias: RestBias | None = None,
        threads: int | None = None,
        n_bins: int = 24,
    ) -> None:
        if n_points < 2:
            raise ValueError(f"n_points must be >= 2, got {n_points}")
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T_G_cam, dtype=np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"need a 3x3 K and a 4x4 T_G_cam, got {K.shape} and {T.shape}")
        if rest_bias is not None and rest_bias.bias.shape[1:] != (n_points, 4):
            raise ValueError(
                f"rest bias has {rest_bias.bias.shape[1]} points per finger, perception.n_points is {n_points}; "
                "re-run calibrate-noise-floor"
            )
        self.model = model.eval()
        self.K = K
        self.T = T
        self.n_points = int(n_points)
        self.shape = shape or FingerShape()
        self.tracker = EdgeTracker(gates)
        self.spline = EdgeSpline()
        self.rest_bias = rest_bias
        if threads is not None:
            # process-wide and costly to change: set once here, never per frame
            torch.set_num_threads(int(threads))
        self.n_bins = n_bins
        self._gate = EnergyGate(energy)
        self._seq = 0
        self._s = np.linspace(0.0, 1.0, self.n_points)
        self._last_vdf: Float32Array = np.zeros((self.n_points, 4), dtype=np.float32)
        self._widths = WidthHistory()
        self._last_frame: tuple[int, float] | None = None
        self._last_out: PerceptionOutput | None = None
        self._sample_grid: tuple[tuple[int, int], npt.NDArray[np.intp], npt.NDArray[np.intp]] | None = None
        self.last: FrameDiagnostics | None = None

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        self._gate.reset()
        self.tracker.reset()
        self._widths.clear()
        self._seq = 0
        self._last_frame = None
        self._last_out = None
        self._last_vdf = np.zeros((self.n_points, 4), dtype=np.float32)
        self.last = None

    def process(self, wrist: RGBDFrame | None, gripper: GripperState, t: float) -> PerceptionOutput:
        self._widths.add(gripper)
        if wrist is None:
            state = self.tracker.update(_EMPTY, (0.0, 0.0))
            return self._emit(t, state, None, fresh=False)
        key = (int(wrist.seq), float(wrist.t_host))
        if self._last_out is not None and key == self._last_frame:
            # the same frame again (no new one since the last tick): nothing new was measured, so
            # neither the tracker nor the EMA advances; the output keeps the frame's capture time
            out = dataclasses.replace(self._last_out, seq=self._seq)
            self._seq += 1
            return out
        vdf, diag = self.vdf_of(wrist.color, wrist.depth, self._widths.at(float(wrist.t_host)))
        self.last = diag
        self._last_frame = key
        out = self._emit(float(wrist.t_host), diag.state, vdf, fresh=True)
        self._last_out = out
        return out

    # ------------------------------------------------------------------ pipeline
    def segment(self, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network labels ``(h, w)`` at network resolution and the depth resized to match.

        The depth is sampled nearest-neighbour at the full-resolution pixels of
        :meth:`_grid` (what ``cv2.INTER_NEAREST`` picks), so every value keeps the exact pixel
        coordinates it was measured at for back-projection.
        """
        h, w = INPUT_HW
        rgb = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        rows, cols = self._grid(depth.shape[:2])
        d = depth[rows[:, None], cols[None, :]]
        x = np.empty((1, 4, h, w), dtype=np.float32)
        x[0, :3] = rgb.transpose(2, 0, 1) * np.float32(1.0 / 255.0)
        x[0, 3] = np.clip(d, 0.0, DEPTH_RANGE_M) * np.float32(1.0 / DEPTH_RANGE_M)
        with torch.inference_mode():
            logits = self.model(torch.from_numpy(x))[0].numpy()
        # numpy's argmax over the class axis: torch's reduces over the outer dimension ~20x
        # slower (5 ms of a 9 ms frame at 2 threads); same result, ties go to the lower class
        labels: np.ndarray = np.argmax(logits, axis=0).astype(np.uint8)
        return labels, d

    def _grid(self, full_hw: tuple[int, int]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """Full-resolution row and column of each network-resolution depth sample:
        ``floor(i * full / small)``, the pixel ``cv2.INTER_NEAREST`` reads."""
        if self._sample_grid is None or self._sample_grid[0] != full_hw:
            h, w = INPUT_HW
            rows = np.minimum((np.arange(h) * (full_hw[0] / h)).astype(np.intp), full_hw[0] - 1)
            cols = np.minimum((np.arange(w) * (full_hw[1] / w)).astype(np.intp), full_hw[1] - 1)
            self._sample_grid = (full_hw, rows, cols)
        return self._sample_grid[1], self._sample_grid[2]

    def points_of(self, mask: np.ndarray, depth: np.ndarray, full_hw: tuple[int, int]) -> FloatArray:
        """Back-project the masked pixels with valid depth into G, ``(P, 3)``.

        ``mask`` and ``depth`` are at network resolution; each sample is back-projected at the
        full-resolution pixel it was read from (:meth:`_grid`) with the camera's intrinsics.
        """
        rows, cols = self._grid(full_hw)
        v, u = np.nonzero(mask & (depth > 0))
        z = depth[v, u].astype(np.float64)
        K = self.K
        uf, vf = cols[u].astype(np.float64), rows[v].astype(np.float64)
        pts = np.column_stack([(uf - K[0, 2]) * z / K[0, 0], (vf - K[1, 2]) * z / K[1, 1], z])
        g = pts @ self.T[:3, :3].T + self.T[:3, 3]
        L, hz = self.shape.length, self.shape.half_height
        # only where a finger can be: mislabelled occluder or background pixels fall outside
        keep = (np.abs(g[:, 2]) <= 3.0 * hz) & (g[:, 1] >= -0.1 * L) & (g[:, 1] <= 1.1 * L) & (np.abs(g[:, 0]) < 0.1)
        out: FloatArray = g[keep]
        return out

    def edge_of(self, prof: Profile) -> FloatArray:
        """The fitted edge ``(N, 3)`` in G at the sampling positions (NaN beyond the observed span)."""
        L = self.shape.length
        out = np.full((self.n_points, 3), np.nan)
        out[:, 1] = self._s * L
        coef = self.spline.fit(prof.s, np.column_stack([prof.x, prof.z]), prof.count.astype(np.float64))
        if coef is None:
            return out
        ok = np.isfinite(prof.x) & np.isfinite(prof.z)
        half_bin = 0.5 / self.n_bins
        lo, hi = float(prof.s[ok].min()) - half_bin, float(prof.s[ok].max()) + half_bin
        inside = (self._s >= lo) & (self._s <= hi)
        xz = self.spline.evaluate(coef, self._s[inside])
        out[inside, 0] = xz[:, 0]
        out[inside, 2] = xz[:, 1]
        return out

    def rest_edges(self, width: float) -> tuple[FloatArray, FloatArray]:
        ys = self._s * self.shape.length
        zeros = np.zeros_like(ys)
        left = np.column_stack([np.full_like(ys, -width / 2), ys, zeros])
        right = np.column_stack([np.full_like(ys, width / 2), ys, zeros])
        return left, right

    def vdf_of(self, color: np.ndarray, depth: np.ndarray, width: float) -> tuple[Float32Array, FrameDiagnostics]:
        """VDF ``(N, 4)`` of one frame (filled) and the tracker's verdict (advances the tracker)."""
        labels, d_small = self.segment(color, depth)
        seg = self.tracker.segment(labels)
        full_hw = (int(depth.shape[0]), int(depth.shape[1]))
        profs = tuple(
            finger_profile(self.points_of(seg.masks[i], d_small, full_hw), side, self.shape, n_bins=self.n_bins)
            for i, side in enumerate(("left", "right"))
        )
        cov = (profs[0].coverage, profs[1].coverage)
        state = self.tracker.update(seg, cov)
        rest_l, rest_r = self.rest_edges(width)
        raw = sample_vdf(self.edge_of(profs[0]), self.edge_of(profs[1]), rest_l, rest_r, self.n_points)
        bias = self.rest_bias.at(width) if self.rest_bias is not None else None
        vdf = fill_missing(anchor_root(raw, bias))
        if bias is not None:
            vdf = (vdf - bias).astype(np.float32)
        return vdf, FrameDiagnostics(state=state, masks=seg.masks, coverage=cov, profiles=(profs[0], profs[1]))

    def _emit(self, t: float, state: TrackState, vdf: Float32Array | None, fresh: bool) -> PerceptionOutput:
        status = state.status
        ok = self.tracker.memory.finger_ok
        if vdf is not None and state is TrackState.DEGRADED and ok[0] != ok[1]:
            vdf = mirror_hidden(vdf, hidden_left=not ok[0])
            state = TrackState.TRACK  # for the energy update only; the status stays DEGRADED
        if state is TrackState.TRACK and vdf is not None:
            reading = self._gate.update(vdf)
            self._last_vdf = vdf
        else:
            reading = self._gate.decay()
            if vdf is not None and state is TrackState.DEGRADED:
                self._last_vdf = vdf
        valid = fresh and state in (TrackState.TRACK, TrackState.DEGRADED)
        seq = self._seq
        self._seq += 1
        return PerceptionOutput(
            t_capture=t,
            seq=seq,
            vdf=self._last_vdf.copy(),
            energy=reading.energy,
            c_raw=reading.c_raw,
            c_t=reading.c,
            status=status,
            valid=valid,
        )


_NOTHING = FingerQuality(area=0, components=0, overlap=0.0)
_EMPTY = Segmented(masks=np.zeros((2, 1, 1), dtype=bool), quality=(_NOTHING, _NOTHING))  # a missing frame


def anchor_root(raw: Float32Array, bias: FloatArray | None = None) -> Float32Array:
    """Pin the root sample of each observed finger to its rest position where it was not seen.

    The fingers are clamped at the root: whatever the load, the edge leaves the root at its
    undeformed position (``d_0 = 0``, or the calibrated rest bias there). When the root part of
    a finger is hidden (an occluder near the camera), depth completion then interpolates from
    the root to the first visible sample instead of holding that sample's deformation all the
    way to the root. A finger with no observed sample stays unknown (all NaN)."""
    out = raw.copy()
    seen: npt.NDArray[np.bool_] = np.asarray(np.isfinite(out).any(axis=0))
    for c in range(out.shape[1]):
        if seen[c] and not np.isfinite(out[0, c]):
            out[0, c] = 0.0 if bias is None else bias[0, c]
    return out


def mirror_hidden(vdf: Float32Array, hidden_left: bool) -> Float32Array:
    """Replace the hidden finger's columns by the visible one's mirror image (x flips sign)."""
    out = vdf.copy()
    if hidden_left:
        out[:, 0], out[:, 1] = -vdf[:, 2], vdf[:, 3]
    else:
        out[:, 2], out[:, 3] = -vdf[:, 0], vdf[:, 1]
    return out


def load_segnet(path: Path | None = None) -> SegNet:
    model = SegNet()
    load_weights(model, path or DEFAULT_WEIGHTS)
    return model.eval()


def build_vision_perception(
    cfg: Config,
    hal: Hal,
    weights: Path | None = None,
    gates: TrackerGates | None = None,
) -> VisionPerception:
    """The engine for the HAL's wrist camera: intrinsics and extrinsics from the camera, finger
    shape from the simulator's geometry when there is one, energy constants and rest bias
    from ``perception.calibration_file`` when it is set."""
    from vista_rt.perception.calibrate import load_calibration

    cam = hal.cameras.get("wrist")
    if cam is None:
        raise ValueError("vision perception needs a wrist camera (hal.cameras.wrist)")
    ext = cam.extrinsics
    if ext.parent != "gripper_root":
        raise ValueError(f"wrist camera extrinsics must be relative to gripper_root, got parent {ext.parent!r}")
    i = cam.intrinsics
    K = np.array([[i.fx, 0.0, i.cx], [0.0, i.fy, i.cy], [0.0, 0.0, 1.0]])
    shape = FingerShape()
    world = hal.extras.get("sim_world")
    geometry = getattr(world, "geometry", None)
    if geometry is not None:
        shape = FingerShape(length=float(geometry.finger_length), half_height=float(geometry.finger_width) / 2)
    energy = cfg.perception.energy
    rest: RestBias | None = None
    path = cfg.perception.calibration_file
    if path is not None and Path(path).is_file():
        cal = load_calibration(Path(path))
        energy = cal.energy(energy)
        rest = cal.rest_bias
        if rest is not None and rest.bias.shape[1] != cfg.perception.n_points:
            log.warning("perception.calibration_n_points", file=str(path), reason="n_points differs; rest bias unused")
            rest = None
    elif path is not None:
        log.warning("perception.calibration_missing", file=str(path), using="config energy constants")
    model = load_segnet(weights)
    log.info("perception.vision", weights=str(weights or DEFAULT_WEIGHTS), tau_noise=energy.tau_noise)
    return VisionPerception(model, K, np.asarray(ext.matrix), cfg.perception.n_points, energy, shape, gates, rest)
