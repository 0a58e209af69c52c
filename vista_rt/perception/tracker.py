"""Streaming finger-edge tracker: ``(M_t, memory_t) = Φ(I_t, memory_{t-1})``.

Per frame the segmentation network's label map ``I_t`` is turned into the two finger masks
``M_t`` using a fixed-size memory (O(1) in sequence length): the last good mask of each
finger (a ``(2, h, w)`` boolean image), the state and two counters. In TRACK the memory is a
region of interest: connected components that do not touch the dilated last good mask are
discarded (spurious blobs, the object, occluder edges). Quality gates per finger:

* mask area within ``[min_area, max_area]`` px (at network resolution),
* at most ``max_components`` connected components after cleaning,
* consistency: the share of the mask inside the dilated last good mask >= ``min_overlap``,
* profile coverage (fraction of the finger's length with an edge estimate, measured by the
  engine after back-projection) >= ``min_coverage`` (low on purpose: a finger cut in half
  by an occluder is still tracked, see :func:`vista_rt.perception.engine.anchor_root`).

State machine::

    ACQUIRE --(acquire_frames good frames)--> TRACK
    TRACK   --(a gate fails)--> DEGRADED --(good frame)--> TRACK
    DEGRADED --(lost_after bad frames in a row)--> LOST --(good frame)--> ACQUIRE ...

In DEGRADED and LOST (and while acquiring) the engine decays ``c_t`` toward 0 and marks the
output -- except when exactly one finger is hidden while the other passes every gate (an
occluder over one finger): the engine then mirrors the visible finger's field onto the hidden
one (the fin-ray fingers deform symmetrically about the grasp) and keeps updating the energy,
still reporting DEGRADED. The service reports every status change to the watchdog.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from vista_rt.perception.base import TrackerStatus
from vista_rt.perception.edges import BoolArray, clean_mask, count_components


class TrackState(enum.Enum):
    ACQUIRE = "acquire"
    TRACK = "track"
    DEGRADED = "degraded"
    LOST = "lost"

    @property
    def status(self) -> TrackerStatus:
        """The :class:`TrackerStatus` reported in :class:`PerceptionOutput`."""
        if self is TrackState.TRACK:
            return TrackerStatus.TRACK
        if self is TrackState.LOST:
            return TrackerStatus.LOST
        return TrackerStatus.DEGRADED  # DEGRADED, and ACQUIRE (edges seen, not yet confirmed)


@dataclass(frozen=True, slots=True)
class TrackerGates:
    min_area: int = 30  # px at network resolution: the root or tip an occluder leaves still counts
    max_area: int = 6000
    max_components: int = 3
    min_overlap: float = 0.6
    # a short piece of the finger is often all an occluder near the camera leaves (the root
    # above it or the tip below it); the root anchor and depth completion fill in the rest, and
    # the energy of that piece still separates contact from free motion
    # (tools/eval_perception.py). 0.08: two of the engine's 24 bins, the least an edge spline
    # is fitted to.
    min_coverage: float = 0.08
    acquire_frames: int = 2
    lost_after: int = 5
    roi_dilate_px: int = 9
    open_px: int = 3
    min_component_area: int = 15

    def __post_init__(self) -> None:
        if not (0 < self.min_area < self.max_area and self.max_components >= 1):
            raise ValueError(f"tracker gates need 0 < min_area < max_area and max_components >= 1, got {self}")
        if not (0 <= self.min_overlap <= 1 and 0 <= self.min_coverage <= 1):
            raise ValueError(f"tracker gates min_overlap and min_coverage must lie in [0, 1], got {self}")
        if self.acquire_frames < 1 or self.lost_after < 1 or self.roi_dilate_px < 1:
            raise ValueError(f"tracker gates acquire_frames, lost_after, roi_dilate_px must be >= 1, got {self}")


@dataclass(frozen=True, slots=True)
class FingerQuality:
    area: int
    components: int
    overlap: float  # share inside the dilated last good mask (1.0 when no memory)

    def passes(self, g: TrackerGates) -> bool:
        return (
            g.min_area <= self.area <= g.max_area
            and self.components <= g.max_components
            and (self.overlap >= g.min_overlap)
        )


@dataclass
class TrackerMemory:
    """Fixed-size memory: last good masks, state and counters."""

    last_good: BoolArray | None = None
    state: TrackState = TrackState.ACQUIRE
    good_run: int = 0
    bad_run: int = 0
    partial_run: int = 0
    transitions: list[tuple[TrackState, TrackState]] = field(default_factory=list)
    finger_ok: tuple[bool, bool] = (False, False)  # this frame's per-finger gate result


@dataclass(frozen=True, slots=True)
class Segmented:
    """Masks of this frame (before the coverage gate) and their quality."""

    masks: BoolArray  # (2, h, w): left, right
    quality: tuple[FingerQuality, FingerQuality]


class EdgeTracker:
    """The gated state machine around the per-frame segmentation."""

    def __init__(self, gates: TrackerGates | None = None) -> None:
        self.gates = gates or TrackerGates()
        self.memory = TrackerMemory()
        k = self.gates.roi_dilate_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

    @property
    def state(self) -> TrackState:
        return self.memory.state

    def reset(self) -> None:
        self.memory = TrackerMemory()

    def segment(self, labels: npt.NDArray[np.integer]) -> Segmented:
        """Clean masks of both fingers from a label map, restricted to the memory's ROI."""
        g = self.gates
        mem = self.memory
        masks = np.zeros((2, *labels.shape), dtype=bool)
        quals: list[FingerQuality] = []
        for i, cls in enumerate((1, 2)):
            m = clean_mask(labels == cls, g.open_px, g.min_component_area)
            overlap = 1.0
            if mem.last_good is not None and mem.state in (TrackState.TRACK, TrackState.DEGRADED):
                roi = cv2.dilate(mem.last_good[i].astype(np.uint8), self._kernel).astype(bool)
                area_all = int(m.sum())
                overlap = float((m & roi).sum()) / area_all if area_all else 0.0
                m = _components_touching(m, roi)
            masks[i] = m
            quals.append(FingerQuality(area=int(m.sum()), components=count_components(m), overlap=overlap))
        return Segmented(masks=masks, quality=(quals[0], quals[1]))

    def update(self, seg: Segmented, coverage: tuple[float, float]) -> TrackState:
        """Advance the state machine with this frame's gates; returns the new state."""
        g = self.gates
        mem = self.memory
        ok = [q.passes(g) and cov >= g.min_coverage for q, cov in zip(seg.quality, coverage, strict=True)]
        good = all(ok)
        partial = ok[0] != ok[1]  # one finger passes, the other is hidden
        mem.finger_ok = (ok[0], ok[1])
        prev = mem.state
        if good:
            mem.good_run += 1
            mem.bad_run = 0
            mem.partial_run = 0
            mem.last_good = seg.masks.copy()
        else:
            mem.good_run = 0
            if partial:
                mem.partial_run += 1
                mem.bad_run = 0  # a finger is still tracked: do not count toward LOST
                if mem.last_good is None:
                    mem.last_good = np.zeros_like(seg.masks)
                i = 0 if ok[0] else 1
                mem.last_good[i] = seg.masks[i]
            else:
                mem.partial_run = 0
                mem.bad_run += 1
        if prev is TrackState.ACQUIRE:
            if mem.good_run >= g.acquire_frames:
                nxt = TrackState.TRACK
            elif mem.partial_run >= g.acquire_frames:
                nxt = TrackState.DEGRADED  # one finger confirmed; the other stays hidden
            else:
                nxt = TrackState.ACQUIRE
        elif prev is TrackState.TRACK:
            nxt = TrackState.TRACK if good else TrackState.DEGRADED
        elif prev is TrackState.DEGRADED:
            lost = mem.bad_run >= g.lost_after
            nxt = TrackState.TRACK if good else (TrackState.LOST if lost else TrackState.DEGRADED)
        else:  # LOST: re-acquire from scratch, the old memory is no longer a valid ROI
            nxt = TrackState.ACQUIRE if good else TrackState.LOST
            if good and g.acquire_frames <= 1:
                nxt = TrackState.TRACK
        if nxt is not prev:
            mem.transitions.append((prev, nxt))
            del mem.transitions[:-16]  # bounded history (memory stays O(1))
        mem.state = nxt
        return nxt


def _components_touching(mask: BoolArray, roi: BoolArray) -> BoolArray:
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    hit = np.zeros(n, dtype=bool)
    hit[np.unique(labels[roi & mask])] = True
    hit[0] = False
    out: BoolArray = hit[labels]
    return out
