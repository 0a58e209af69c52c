"""Train the finger-edge segmentation network on synthetic wrist renders and write the
shipped weights (``vista_rt/perception/weights/segnet.safetensors``).

Data: whole simulated grasp episodes (the foundation's scripted grasp with the oracle
perception), so the frames cover the open gripper, closing, contact and squeezing. Per
episode the scene is randomised (seeded): light intensities and directions, colours of the
table, floor, palm, finger bases, finger edges and the object, the object's shape, size and
position. Labels come from the segmentation render: pixels of ``left_edge_*`` geoms are
class 1, ``right_edge_*`` class 2 -- each finger's segmented strip is its anterior inner
edge (contact face plus the top rim of the edge links). Training adds occluders (random
patches near the camera, labelled background), depth noise and depth holes, colour jitter
and mirror flips (left and right classes swapped).

    MUJOCO_GL=egl .venv/bin/python tools/train_segnet.py            # ~4-6 min on 2 cores
    MUJOCO_GL=egl .venv/bin/python tools/train_segnet.py --episodes 4 --steps 100 --out /tmp/s.safetensors

Held-out evaluation (tools/eval_perception.py) uses the same capture code with seeds from
another range and the complementary hue bands (``split="eval"``).
"""

from __future__ import annotations

import argparse
import asyncio
import colorsys
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hw.types import EdgeGroundTruth, GripperState, RGBDFrame
from vista_rt.perception.base import PerceptionOutput
from vista_rt.perception.segnet import INPUT_HW

if TYPE_CHECKING:
    from vista_rt.config import Config

TRAIN_SEED0 = 1000
EVAL_SEED0 = 50_000


@dataclass
class Sample:
    color: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 m
    labels: np.ndarray  # (H, W) uint8 at full resolution
    gripper: GripperState
    gt: EdgeGroundTruth
    oracle_vdf: np.ndarray
    oracle_c: float
    episode: int
    t_frame: float = 0.0  # the wrist frame's t_host (capture time), s
    t_frame_device: float = 0.0


@dataclass
class Capture:
    K: np.ndarray
    T_G_cam: np.ndarray
    samples: list[Sample]


def _hue_colour(rng: np.random.Generator, split: str) -> tuple[float, float, float]:
    band = int(rng.integers(0, 6)) * 2 + (0 if split == "train" else 1)  # 12 hue bands, alternate
    h = (band + rng.random()) / 12.0
    s = float(rng.uniform(0.2, 1.0))
    v = float(rng.uniform(0.25, 1.0))
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return (r, g, b)


def randomise_scene(world: Any, rng: np.random.Generator, split: str) -> None:
    """Lighting and colours of the simulated world (under its lock)."""
    import mujoco

    m = world.model
    with world.lock:
        for name in ("table", "floor", "palm", "finger_base", "object", "flange"):
            mid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, name))
            if mid >= 0:
                m.mat_rgba[mid, :3] = _hue_colour(rng, split) if rng.random() < 0.8 else rng.uniform(0.05, 0.95)
        mid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "edge"))
        if mid >= 0:
            base = np.array([0.95, 0.55, 0.1])
            m.mat_rgba[mid, :3] = (
                np.clip(base * rng.uniform(0.6, 1.2, 3), 0, 1) if rng.random() < 0.6 else _hue_colour(rng, split)
            )
        for gid in range(m.ngeom):
            if int(m.geom_matid[gid]) < 0 and rng.random() < 0.5:
                m.geom_rgba[gid, :3] = rng.uniform(0.05, 0.95, 3)
        m.vis.headlight.ambient[:] = rng.uniform(0.1, 0.5)
        m.vis.headlight.diffuse[:] = rng.uniform(0.2, 0.7)
        for lid in range(m.nlight):
            m.light_diffuse[lid] = rng.uniform(0.2, 0.9) * rng.uniform(0.8, 1.0, 3)
            d = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
            m.light_dir[lid] = d / np.linalg.norm(d)


def capture_config(seed: int, obj: dict[str, Any]) -> Config:
    """The configuration of one capture episode: the sim grasping task with ``obj``.

    The reference is the simulator's ground truth: it drives the scripted expert and gives
    oracle_vdf / oracle_c (the vision default would compare the engine against itself). The
    expert is named, not ``auto``, which would pick the shipped learned policy and change the
    frames whenever a checkpoint changes.
    """
    from vista_rt.config import Config

    return Config.model_validate(
        {
            "recorder": {"enabled": False},
            "seed": seed,
            "hal": {"sim": {"object": obj}},
            "perception": {"mode": "oracle"},
            "policy": {"name": "expert"},
        }
    )


def capture(n_episodes: int, seed0: int, split: str, every: int = 1, progress: bool = True) -> Capture:
    """Run ``n_episodes`` scripted grasp episodes (seeded, randomised) and keep every
    ``every``-th wrist frame with its labels and ground truth."""
    import mujoco

    import vista_rt.app as app

    samples: list[Sample] = []
    meta: dict[str, np.ndarray] = {}

    for ep in range(n_episodes):
        seed = seed0 + ep
        rng = np.random.default_rng(seed)
        shape = "cylinder" if rng.random() < 0.4 else "box"
        obj = {
            "shape": shape,
            "width": float(rng.uniform(0.025, 0.06)),
            "height": float(rng.uniform(0.04, 0.08)),
            "position_noise": 0.02,
        }
        cfg = capture_config(seed, obj)

        class _Cap:
            name = "capture"

            def __init__(self, inner: Any, world: Any, hal: Any, rng: np.random.Generator, ep: int) -> None:
                self.inner, self.world, self.k, self.rng, self.ep = inner, world, 0, rng, ep
                cam = hal.cameras["wrist"]
                i = cam.intrinsics
                meta["K"] = np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
                meta["T"] = np.asarray(cam.extrinsics.matrix, dtype=np.float64)
                lut = np.zeros(world.model.ngeom + 1, dtype=np.uint8)
                for g in range(world.model.ngeom):
                    n = mujoco.mj_id2name(world.model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
                    lut[g] = 1 if n.startswith("left_edge_") else 2 if n.startswith("right_edge_") else 0
                self.lut = lut  # index -1 (no geom) reads the last entry: background

            def reset(self) -> None:
                randomise_scene(self.world, self.rng, split)
                self.inner.reset()

            def process(self, wrist: RGBDFrame | None, grip: GripperState, t: float) -> PerceptionOutput:
                out: PerceptionOutput = self.inner.process(wrist, grip, t)
                self.k += 1
                if wrist is not None and self.k % every == 0:
                    seg = self.world.render_segmentation("wrist")
                    samples.append(
                        Sample(
                            color=wrist.color,
                            depth=wrist.depth,
                            labels=self.lut[seg],
                            gripper=grip,
                            gt=self.world.edge_ground_truth(),
                            oracle_vdf=out.vdf,
                            oracle_c=out.c_t,
                            episode=self.ep,
                            t_frame=float(wrist.t_host),
                            t_frame_device=float(wrist.t_device),
                        )
                    )
                return out

        original = app.make_perception

        def make(c: Any, h: Any, o: Any = original, r: np.random.Generator = rng, e: int = ep) -> Any:
            return _Cap(o(c, h), app.sim_world(h), h, r, e)

        app.make_perception = make  # type: ignore[assignment]
        try:
            asyncio.run(app.run_episodes(cfg))
        finally:
            app.make_perception = original
        if progress:
            print(f"  captured episode {ep + 1}/{n_episodes} (seed {seed}): {len(samples)} frames", flush=True)
    return Capture(K=meta["K"], T_G_cam=meta["T"], samples=samples)


# ---------------------------------------------------------------------------- augmentation
def augment(
    color: np.ndarray, depth: np.ndarray, labels: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Network-resolution colour (h, w, 3) float [0,1], depth (h, w) m, labels (h, w)."""
    h, w = labels.shape
    c = color * rng.uniform(0.6, 1.3, 3)[None, None, :] + rng.uniform(-0.1, 0.1)
    c = np.clip(c + rng.normal(0, 0.01, c.shape), 0, 1)
    d = depth.copy()
    lab = labels.copy()
    if rng.random() < 0.5:  # depth noise ~ d^2 (RealSense-like)
        sd = rng.uniform(0.0, 0.02)
        d = np.where(d > 0, d + rng.standard_normal(d.shape) * sd * d * d, 0.0)
    if rng.random() < 0.4:  # depth holes in 4 px blocks
        frac = rng.uniform(0.0, 0.15)
        holes = rng.random((h // 4 + 1, w // 4 + 1)) < frac
        d[np.kron(holes, np.ones((4, 4), dtype=bool))[:h, :w]] = 0.0
    for _ in range(int(rng.integers(0, 3))):  # occluders near the camera
        ph, pw = int(rng.integers(h // 8, h // 2)), int(rng.integers(w // 8, w // 2))
        y0, x0 = int(rng.integers(0, h - ph)), int(rng.integers(0, w - pw))
        c[y0 : y0 + ph, x0 : x0 + pw] = rng.uniform(0, 1, 3) * rng.uniform(0.7, 1.0, (ph, pw, 1))
        d[y0 : y0 + ph, x0 : x0 + pw] = rng.uniform(0.02, 0.04) if rng.random() < 0.8 else 0.0
        lab[y0 : y0 + ph, x0 : x0 + pw] = 0
    if rng.random() < 0.5:  # mirror: the wrist camera is centred between the fingers
        c, d, lab = c[:, ::-1], d[:, ::-1], lab[:, ::-1]
        lab = np.where(lab == 1, 2, np.where(lab == 2, 1, lab))
    return c.astype(np.float32), d.astype(np.float32), lab.astype(np.int64)


def to_net_res(s: Sample) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import cv2

    h, w = INPUT_HW
    c = cv2.resize(s.color, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    d = cv2.resize(s.depth, (w, h), interpolation=cv2.INTER_NEAREST)
    lab = cv2.resize(s.labels, (w, h), interpolation=cv2.INTER_NEAREST)
    return c, d, lab


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=14)
    ap.add_argument("--every", type=int, default=2, help="keep every k-th frame of an episode")
    ap.add_argument("--steps", type=int, default=1400)
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    default_out = Path(__file__).resolve().parents[1] / "vista_rt/perception/weights/segnet.safetensors"
    ap.add_argument("--out", type=Path, default=default_out)
    args = ap.parse_args()

    import torch
    import torch.nn.functional as F

    from vista_rt.perception.segnet import DEPTH_RANGE_M, SegNet, count_parameters
    from vista_rt.perception.weights import save_weights

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    print(f"capturing {args.episodes} randomised episodes ...", flush=True)
    cap = capture(args.episodes, TRAIN_SEED0, "train", every=args.every)
    data = [to_net_res(s) for s in cap.samples]
    t_cap = time.perf_counter() - t0
    frac = np.mean([np.mean(lab > 0) for _, _, lab in data])
    print(f"{len(data)} frames in {t_cap:.0f} s; edge pixels {100 * frac:.1f}%", flush=True)

    model = SegNet()
    print(f"SegNet: {count_parameters(model)} parameters", flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps, pct_start=0.1)
    class_w = torch.tensor([1.0, 3.0, 3.0])
    model.train()
    t1 = time.perf_counter()
    for step in range(1, args.steps + 1):
        idx = rng.integers(0, len(data), args.batch)
        xs, ys = [], []
        for i in idx:
            c, d, lab = augment(*data[int(i)], rng)
            dn = np.clip(d, 0.0, DEPTH_RANGE_M) / DEPTH_RANGE_M
            xs.append(np.concatenate([c.transpose(2, 0, 1), dn[None]], axis=0))
            ys.append(lab)
        x = torch.from_numpy(np.stack(xs).astype(np.float32))
        y = torch.from_numpy(np.stack(ys))
        logits = model(x)
        loss: torch.Tensor = F.cross_entropy(logits, y, weight=class_w)
        opt.zero_grad(set_to_none=True)
        torch.autograd.backward(loss)
        opt.step()
        sched.step()
        if step % 200 == 0 and step < args.steps:  # checkpoint: a long run on a busy machine keeps its progress
            model.eval()
            save_weights(model, args.out, {"arch": "SegNet", "width": "16", "steps": f"{step}/{args.steps}"})
            model.train()
        if step % 50 == 0 or step == 1:
            with torch.no_grad():
                pred = logits.argmax(1)
                ious = []
                for k in (1, 2):
                    inter = ((pred == k) & (y == k)).sum().item()
                    union = ((pred == k) | (y == k)).sum().item()
                    ious.append(inter / max(union, 1))
            el = time.perf_counter() - t1
            print(
                f"step {step}/{args.steps} loss {loss.item():.4f} IoU L {ious[0]:.3f} R {ious[1]:.3f} "
                f"({el:.0f} s, eta {el / step * (args.steps - step):.0f} s)",
                flush=True,
            )
    model.eval()
    meta = {
        "arch": "SegNet",
        "width": "16",
        "input_hw": f"{INPUT_HW[0]}x{INPUT_HW[1]}",
        "episodes": str(args.episodes),
        "steps": str(args.steps),
        "seed": str(args.seed),
        "train_seconds": f"{time.perf_counter() - t1:.0f}",
    }
    save_weights(model, args.out, meta)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB) in {time.perf_counter() - t0:.0f} s total")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
