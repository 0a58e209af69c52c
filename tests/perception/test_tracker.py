"""The tracker's state machine: acquisition, gripper out of view, sudden occlusion, recovery."""

from __future__ import annotations

import numpy as np

from vista_rt.config import EnergyConfig
from vista_rt.perception.base import TrackerStatus
from vista_rt.perception.energy import EnergyGate
from vista_rt.perception.tracker import EdgeTracker, TrackState

H, W = 120, 212


def labels(left: bool = True, right: bool = True, shift: int = 0, blob: bool = False) -> np.ndarray:
    lab = np.zeros((H, W), dtype=np.uint8)
    if left:
        lab[20:110, 60 + shift : 68 + shift] = 1
    if right:
        lab[20:110, 144 - shift : 152 - shift] = 2
    if blob:
        lab[0:12, 0:40] = 1  # far from the last good mask
    return lab


def step(tr: EdgeTracker, lab: np.ndarray, cov: float = 0.8) -> TrackState:
    seg = tr.segment(lab)
    return tr.update(seg, (cov, cov))


def test_acquire_then_track() -> None:
    tr = EdgeTracker()
    assert step(tr, labels()) is TrackState.ACQUIRE
    assert step(tr, labels()) is TrackState.TRACK
    assert TrackState.ACQUIRE.status is TrackerStatus.DEGRADED


def test_gripper_out_of_view_degrades_then_loses_then_reacquires() -> None:
    tr = EdgeTracker()
    for _ in range(3):
        step(tr, labels())
    empty = np.zeros((H, W), dtype=np.uint8)
    states = [step(tr, empty) for _ in range(tr.gates.lost_after)]
    assert states[0] is TrackState.DEGRADED
    assert states[-1] is TrackState.LOST and TrackState.LOST.status is TrackerStatus.LOST
    assert step(tr, labels()) is TrackState.ACQUIRE
    assert step(tr, labels()) is TrackState.TRACK
    assert (TrackState.DEGRADED, TrackState.LOST) in tr.memory.transitions


def test_sudden_occlusion_of_one_finger_then_recovery() -> None:
    tr = EdgeTracker()
    for _ in range(3):
        step(tr, labels())
    assert step(tr, labels(left=False)) is TrackState.DEGRADED
    assert step(tr, labels(left=False)) is TrackState.DEGRADED
    assert step(tr, labels()) is TrackState.TRACK


def test_low_coverage_fails_the_gate() -> None:
    tr = EdgeTracker()
    for _ in range(3):
        step(tr, labels())
    assert step(tr, labels(), cov=0.04) is TrackState.DEGRADED  # less than two bins of 24


def test_a_finger_cut_short_by_an_occluder_is_still_tracked() -> None:
    # an occluder near the camera leaves a short piece of each finger (root or tip): that piece
    # keeps the tracker in TRACK, so the energy of what is seen still updates c_t
    tr = EdgeTracker()
    for _ in range(3):
        step(tr, labels())
    short = np.zeros((H, W), dtype=np.uint8)
    short[20:32, 60:68] = 1  # 96 px: the roots only
    short[20:32, 144:152] = 2
    for _ in range(5):
        assert step(tr, short, cov=0.1) is TrackState.TRACK


def test_roi_memory_rejects_far_blobs_and_follows_motion() -> None:
    tr = EdgeTracker()
    for _ in range(3):
        step(tr, labels())
    seg = tr.segment(labels(blob=True, shift=2))
    assert not seg.masks[0][0:12, 0:40].any()  # blob outside the ROI is dropped
    assert seg.masks[0][50, 63]
    assert tr.update(seg, (0.8, 0.8)) is TrackState.TRACK
    for k in range(1, 8):  # the fingers close slowly: the ROI follows
        assert step(tr, labels(shift=2 * k)) is TrackState.TRACK


def test_memory_is_fixed_size() -> None:
    tr = EdgeTracker()
    empty = np.zeros((H, W), dtype=np.uint8)
    for i in range(300):
        step(tr, labels() if (i // 7) % 2 == 0 else empty)
    assert len(tr.memory.transitions) <= 16
    assert tr.memory.last_good is not None and tr.memory.last_good.shape == (2, H, W)


def test_decay_drives_confidence_toward_zero() -> None:
    gate = EnergyGate(EnergyConfig())
    for _ in range(10):
        gate.update(np.full((16, 4), 0.003))
    c_hi = gate.c
    for _ in range(8):
        gate.decay()
    assert c_hi > 0.9 and gate.c < 0.01
