"""Tiny synthetic demonstration datasets in the real ``vista-rt record`` layout (zarr v3,
written through :class:`vista_rt.recording.DatasetWriter` with the recorder's attributes)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import torch

from vista_rt.record import ACTION_COLUMNS, LAYOUT, STATE_COLUMNS
from vista_rt.recording import DatasetWriter

# a model small enough for unit tests (~30 k parameters)
TINY_MODEL: dict[str, Any] = {
    "point_hidden": (16, 32),
    "point_out": 16,
    "state_hidden": (16, 16),
    "def_dim": 16,
    "def_channels": (8, 16),
    "def_model": 16,
    "def_heads": 2,
    "def_layers": 1,
    "def_mlp_hidden": 32,
    "tactile_dim": 16,
    "down_dims": (16, 32),
    "step_embed_dim": 16,
    "n_groups": 4,
    "num_inference_steps": 3,
}


def episode(
    length: int, rng: np.random.Generator, *, points: int = 32, wrist_points: int = 16, n_vdf: int = 8,
    tactile: tuple[int, int] | None = None, offset: int = 0,
) -> dict[str, npt.NDArray[Any]]:  # fmt: skip
    """One approach-squeeze-lift episode: the TCP descends then lifts, the gripper closes while
    in contact (increments -2 mm), the VDF grows with contact."""
    t = np.linspace(0.0, 1.0, length, dtype=np.float64)
    z = 0.2 - 0.15 * np.minimum(t * 2, 1.0) + 0.1 * np.maximum(t - 0.5, 0.0)
    x = 0.02 * np.sin(3 * t + offset)
    contact = (t > 0.4).astype(np.float64)
    width = 0.08 - 0.03 * np.clip((t - 0.4) * 4, 0.0, 1.0)
    state = np.stack([x, -0.3 + 0 * t, z, np.full_like(t, np.pi), 0 * t, 0 * t, width], axis=1)
    target = np.roll(state[:, :6], -1, axis=0)
    target[-1] = state[-1, :6]
    increment = np.where(contact > 0, -0.002, 0.0)
    increment[-3:] = 0.0
    action = np.concatenate([target, (width + increment)[:, None], increment[:, None]], axis=1)
    cloud = rng.uniform(-0.3, 0.3, size=(length, points, 6)).astype(np.float32)
    cloud[..., 2] = rng.uniform(0.0, 0.2, size=(length, points))
    cloud[..., 3:] = rng.uniform(0, 1, size=(length, points, 3))
    cloud[:, :4, 2] = z[:, None]  # the gripper's points follow the TCP
    wrist = rng.uniform(-0.05, 0.05, size=(length, wrist_points, 6)).astype(np.float32)
    wrist[..., 3:] = np.abs(wrist[..., 3:])
    vdf = (contact[:, None, None] * 0.002 * np.ones((length, n_vdf, 4))).astype(np.float32)
    vdf += rng.normal(0, 1e-4, size=vdf.shape).astype(np.float32)
    out: dict[str, npt.NDArray[Any]] = {
        "point_cloud": cloud,
        "wrist_point_cloud": wrist,
        "state": state.astype(np.float32),
        "action": action.astype(np.float32),
        "vdf": vdf,
        "c_t": contact.astype(np.float32),
        "energy": (contact * 0.002).astype(np.float32),
        "timestamp": (np.arange(length) * 0.05).astype(np.float64),
    }
    if tactile is not None:
        img = np.zeros((length, *tactile, 3), dtype=np.uint8)
        img[..., 0] = (contact * 200).astype(np.uint8)[:, None, None]
        out["tactile"] = img
    return out


def write_dataset(
    path: Path,
    lengths: Sequence[int] = (24, 30, 7, 26),
    *,
    task: str = "grasping",
    seed: int = 0,
    wrist: bool = True,
    tactile: tuple[int, int] | None = None,
    points: int = 32,
) -> Path:
    rng = np.random.default_rng(seed)
    attrs = {
        "layout": LAYOUT,
        "task": task,
        "variants": ["box-4cm"],
        "record": {
            "points": points, "wrist_points": 16, "color": True, "images": False,
            "crop_lo": [-0.3, -0.55, 0.005], "crop_hi": [0.3, -0.1, 0.45],
            "wrist_crop_lo": [-0.0625, -0.005, -0.04], "wrist_crop_hi": [0.0625, 0.11, 0.04],
            "seed": seed, "episodes": len(lengths), "max_attempts": len(lengths),
        },
        "state_columns": list(STATE_COLUMNS),
        "action_columns": list(ACTION_COLUMNS),
    }  # fmt: skip
    with DatasetWriter(path, attrs) as w:
        for i, n in enumerate(lengths):
            ep = episode(n, rng, points=points, tactile=tactile, offset=i)
            if not wrist:
                ep.pop("wrist_point_cloud")
            w.add_episode(**ep)
    return path


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One torch thread (tiny models gain nothing from more; the machine's cores are shared).
    Test modules use it with ``from tests.learning.synth import one_torch_thread``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
