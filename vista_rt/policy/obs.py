"""Live observations -> the dataset's rows, with exactly the conversion ``vista-rt record`` uses.

A learned policy must see at run time what it was trained on. :mod:`vista_rt.record` turns a
recording into rows: depth stored as uint16 in 0.1 mm units, back-projected with
:class:`~vista_rt.record.Backprojector` into the camera's parent frame, cropped to the
:class:`~vista_rt.record.ConvertOptions` boxes and farthest-point sampled with
:func:`~vista_rt.perception.sampling.sample_cloud`; the state is the measured TCP pose with its
rotation vector made continuous (:func:`~vista_rt.record.continuous_rotvec`) plus the gripper
width. This module applies the same steps to one live frame: the depth is quantised to the
recorder's unit first, so the arithmetic is identical bit for bit, and the sampler's start
point comes from a generator the caller seeds like ``record`` does
(``default_rng([episode seed, camera index, frame index])``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hw.types import ArmState, GripperState, RGBDFrame
from vista_rt.perception.sampling import sample_cloud
from vista_rt.policy.base import CameraView
from vista_rt.record import Backprojector, CameraGeometry, ConvertOptions, continuous_rotvec
from vista_rt.recording.store import DEPTH_UNIT_M, encode_depth

#: camera role -> index in the sampler's seed (as in :func:`vista_rt.record.episode_arrays`)
CLOUD_ROLES = {"global": 0, "wrist": 1}
#: camera role -> observation key
CLOUD_KEYS = {"global": "point_cloud", "wrist": "wrist_point_cloud"}


def cloud_seed(seed: int, role: str, frame_index: int) -> np.random.Generator:
    """The sampler generator ``record`` uses for frame ``frame_index`` of camera ``role``."""
    if role not in CLOUD_ROLES:
        raise ValueError(f"no point cloud for camera role {role!r}; expected one of {sorted(CLOUD_ROLES)}")
    return np.random.default_rng([seed, CLOUD_ROLES[role], frame_index])


@dataclass
class CloudConverter:
    """One camera's frames -> fixed-size clouds (crop box and point count from the options)."""

    role: str
    opts: ConvertOptions
    _bp: Backprojector | None = field(default=None, init=False, repr=False)
    _geo_key: bytes = field(default=b"", init=False, repr=False)

    def __post_init__(self) -> None:
        if self.role not in CLOUD_ROLES:
            raise ValueError(f"no point cloud for camera role {self.role!r}; expected one of {sorted(CLOUD_ROLES)}")

    @property
    def points(self) -> int:
        return self.opts.points if self.role == "global" else self.opts.wrist_points

    @property
    def box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        if self.role == "global":
            return self.opts.crop_lo, self.opts.crop_hi
        return self.opts.wrist_crop_lo, self.opts.wrist_crop_hi

    def _backprojector(self, view: CameraView) -> Backprojector:
        K = np.asarray(view.K, dtype=np.float64).reshape(3, 3)
        T = np.asarray(view.T_parent_cam, dtype=np.float64).reshape(4, 4)
        key = K.tobytes() + T.tobytes() + view.parent.encode()
        if self._bp is None or key != self._geo_key:
            self._bp = Backprojector(CameraGeometry(K, T, view.parent))
            self._geo_key = key
        return self._bp

    def cloud(self, view: CameraView, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        """(P, 6) xyz + rgb 0-1 (or (P, 3) without colour) in the camera's parent frame."""
        expected = "base" if self.role == "global" else "gripper_root"
        if view.parent != expected:
            raise ValueError(f"camera {self.role!r} is mounted on {view.parent!r}; the dataset expects {expected!r}")
        frame = view.frame
        depth = encode_depth(np.asarray(frame.depth, dtype=np.float32))
        color = np.asarray(frame.color) if self.opts.color else None
        lo, hi = self.box
        pts = self._backprojector(view).cloud(depth, color, lo, hi, scale=DEPTH_UNIT_M)
        return sample_cloud(pts, self.points, seed=rng)


def state_row(arm: ArmState, gripper: GripperState, rot_ref: npt.NDArray[np.float64] | None) -> npt.NDArray[np.float64]:
    """``[x, y, z, rx, ry, rz, width]`` with the rotation vector on the branch nearest ``rot_ref``."""
    pose = np.asarray(arm.tcp_pose, dtype=np.float64).reshape(6)
    rv = continuous_rotvec(pose[3:].reshape(1, 3), ref=rot_ref)[0]
    return np.concatenate([pose[:3], rv, [float(gripper.width)]])


def tactile_image(frame: RGBDFrame) -> npt.NDArray[np.float32]:
    """A tactile pad's RGB image (H, W, 3) uint8 -> (3, H, W) float32 in 0-1."""
    color = np.asarray(frame.color)
    if color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f"tactile image must be (H, W, 3) RGB, got shape {color.shape}")
    out: npt.NDArray[np.float32] = np.ascontiguousarray(color.transpose(2, 0, 1), dtype=np.float32) / np.float32(255)
    return out
