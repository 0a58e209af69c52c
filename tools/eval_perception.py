"""Accuracy of the vision perception against sim ground truth on a held-out seeded set.

Held out: seeds from another range than training and the complementary hue bands for every
colour (tools/train_segnet.py ``split="eval"``), so object colours, lighting and poses are not
in the training set. For each condition (clean; 30% of the wrist view occluded by one patch
near the camera; 30% occluded by irregular blobs, the service's ``occlusion-blob`` disturbance;
depth holes) the engine runs over every episode in order and reports:

* VDF error (mm) p50/p95 per channel against the oracle VDF (frames where the tracker is valid),
* contact detection ``c_t > 0.5`` against ground-truth finger contact: precision, recall, F1,
  and the detection delay in frames (first contact frame to first detection, per episode);
  the oracle's own detection is printed as the reference. Under occlusion the episodes are also
  split by what the occluder leaves of the fingers during contact: a finger at least 20% in view,
  or both hidden (no camera sees that contact; c_t is meant to fall to 0 there).

    MUJOCO_GL=egl .venv/bin/python tools/eval_perception.py --episodes 6
    # tuning: other seeds (never the held-out ones), the capture kept between runs
    MUJOCO_GL=egl .venv/bin/python tools/eval_perception.py --episodes 12 --seed0 70000 --cache /tmp/t.pkl

The reference is the simulator's ground truth: the capture runs the expert on the oracle
perception (``perception.mode: oracle``), and every frame is processed with its own capture
time and the gripper state of its tick, as in the service.
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from train_segnet import EVAL_SEED0, Capture, capture

# an episode whose occluder leaves less than this share of either finger's edge pixels in view
# (mean over its contact frames) counts as "both fingers hidden": no camera sees the contact then
# (the paper's limitation: "under complete occlusion ... feature extraction may degrade")
HIDDEN_BELOW = 0.2


def occlude(
    color: np.ndarray, depth: np.ndarray, rng: np.random.Generator, frac: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A patch of ``frac`` of the view near the camera (3 cm), of one random colour; returns the
    occluded colour and depth and the patch's boolean mask."""
    h, w = depth.shape
    ph = int(h * rng.uniform(0.45, 0.8))
    pw = min(w, int(frac * h * w / ph))
    y0, x0 = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
    c, d = color.copy(), depth.copy()
    patch = np.zeros((h, w), dtype=bool)
    patch[y0 : y0 + ph, x0 : x0 + pw] = True
    c[patch] = rng.integers(0, 255, 3, dtype=np.uint8)
    d[patch] = 0.03
    return c, d, patch


def f1_of(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """Precision, recall and F1 of boolean detections against boolean truth."""
    tp, fp, fn = int(np.sum(pred & truth)), int(np.sum(pred & ~truth)), int(np.sum(~pred & truth))
    prec = tp / max(tp + fp, 1)
    rec = tp / max(tp + fn, 1)
    return prec, rec, 2 * prec * rec / max(prec + rec, 1e-9)


def holes(depth: np.ndarray, rng: np.random.Generator, frac: float) -> np.ndarray:
    h, w = depth.shape
    blocks = rng.random((h // 8 + 1, w // 8 + 1)) < frac
    d = depth.copy()
    d[np.kron(blocks, np.ones((8, 8), dtype=bool))[:h, :w]] = 0.0
    return d


def run_condition(cap: Capture, condition: str, seed: int) -> dict[str, float]:
    from vista_rt.config import EnergyConfig
    from vista_rt.perception.engine import VisionPerception, load_segnet
    from vista_rt.tasks.disturbances import Occlusion

    model = load_segnet()
    eng = VisionPerception(model, cap.K, cap.T_G_cam, cap.samples[0].oracle_vdf.shape[0], EnergyConfig())
    rng = np.random.default_rng(seed)
    errs, pred, truth, oracle_pred, delays, o_delays = [], [], [], [], [], []
    episodes: list[int] = []
    blobs, blobs_episode = Occlusion(0.30, shape="blob"), -1
    visible: dict[int, list[tuple[float, float]]] = {}  # per episode, contact frames: share of L / R edge in view
    episode = None
    first_true = first_det = first_odet = None
    for i, s in enumerate(cap.samples):
        if s.episode != episode:
            if episode is not None and first_true is not None:
                delays.append((first_det if first_det is not None else i) - first_true)
                o_delays.append((first_odet if first_odet is not None else i) - first_true)
            episode = s.episode
            eng.reset()
            first_true = first_det = first_odet = None
        color, depth = s.color, s.depth
        patch = None
        if condition == "occluded":
            # one occluder per episode, in the same place on every frame
            color, depth, patch = occlude(color, depth, np.random.default_rng([seed, s.episode]), 0.30)
        elif condition == "occluded-blobs":
            # the service's own disturbance (vista-rt eval --disturbance occlusion-blob:0.3):
            # irregular patches of the same total area, colour and depth zeroed, one set per episode
            if s.episode != blobs_episode:
                blobs.reset(seed * 100_003 + s.episode)
                blobs_episode = s.episode
            patch = blobs.mask("wrist", *depth.shape[:2])
            color, depth = color.copy(), depth.copy()
            color[patch], depth[patch] = 0, 0.0
        if patch is not None:
            if s.gt.in_contact:
                left, right = s.labels == 1, s.labels == 2
                visible.setdefault(s.episode, []).append(
                    tuple(float((m & ~patch).sum()) / max(int(m.sum()), 1) for m in (left, right))  # type: ignore[arg-type]
                )
        elif condition == "depth-holes":
            depth = holes(depth, rng, 0.05)
        from hw.types import RGBDFrame

        out = eng.process(RGBDFrame(i, s.t_frame, s.t_frame_device, color, depth, "eval"), s.gripper, 0.0)
        if out.valid:
            errs.append(np.abs(out.vdf - s.oracle_vdf) * 1000.0)
        det, tru, odet = out.c_t > 0.5, bool(s.gt.in_contact), s.oracle_c > 0.5
        pred.append(det)
        truth.append(tru)
        episodes.append(s.episode)
        oracle_pred.append(odet)
        k = i
        if tru and first_true is None:
            first_true = k
        if det and first_true is not None and first_det is None:
            first_det = k
        if odet and first_true is not None and first_odet is None:
            first_odet = k
    if first_true is not None:
        delays.append((first_det if first_det is not None else len(cap.samples)) - first_true)
        o_delays.append((first_odet if first_odet is not None else len(cap.samples)) - first_true)
    e = np.concatenate([x[None] for x in errs]) if errs else np.full((1, 1, 4), np.nan)
    res: dict[str, float] = {"valid_frac": len(errs) / len(cap.samples)}
    for c, name in enumerate(("dxL", "dzL", "dxR", "dzR")):
        res[f"p50_{name}"] = float(np.percentile(e[:, :, c], 50))
        res[f"p95_{name}"] = float(np.percentile(e[:, :, c], 95))
    ta = np.array(truth, dtype=bool)
    for tag, p in (("", pred), ("oracle_", oracle_pred)):
        res[f"{tag}precision"], res[f"{tag}recall"], res[f"{tag}f1"] = f1_of(np.array(p, dtype=bool), ta)
    if visible:
        # split the episodes by what the occluder left of the fingers during contact
        vis = {ep: np.asarray(v).mean(axis=0) for ep, v in visible.items()}
        hidden = {ep for ep, v in vis.items() if float(v.max()) < HIDDEN_BELOW}
        in_hidden = np.isin(np.array(episodes), sorted(hidden))
        pa = np.array(pred, dtype=bool)
        res["episodes_hidden"] = float(len(hidden))
        res["episodes_seen"] = float(len(vis) - len(hidden))
        for tag, sel in (("seen_", ~in_hidden), ("hidden_", in_hidden)):
            res[f"{tag}precision"], res[f"{tag}recall"], res[f"{tag}f1"] = f1_of(pa[sel], ta[sel])
        res["min_visible"] = float(min(float(v.max()) for v in vis.values()))
    res["delay_frames"] = float(np.mean(delays)) if delays else float("nan")
    res["oracle_delay_frames"] = float(np.mean(o_delays)) if o_delays else float("nan")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument(
        "--seed0",
        type=int,
        default=EVAL_SEED0,
        help=f"first episode seed (default {EVAL_SEED0}, the held-out set; tune on another range)",
    )
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--cache", type=Path, help="pickle of the capture: read if it exists, else written")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    cap: Capture | None = None
    key = (args.episodes, args.seed0)
    if args.cache is not None and args.cache.is_file():
        with args.cache.open("rb") as f:
            cached_key, cached = pickle.load(f)
        if cached_key == key:
            cap = cached
            print(f"capture read from {args.cache}", flush=True)
    if cap is None:
        held_out = " (held-out)" if args.seed0 == EVAL_SEED0 else ""
        print(f"capturing {args.episodes} episodes (seeds {args.seed0}+{held_out}, eval hue bands) ...", flush=True)
        cap = capture(args.episodes, args.seed0, "eval", every=1, progress=False)
        if args.cache is not None:
            with args.cache.open("wb") as f:
                pickle.dump((key, cap), f)
    print(f"{len(cap.samples)} frames, {sum(s.gt.in_contact for s in cap.samples)} in contact", flush=True)
    for cond in ("clean", "occluded", "occluded-blobs", "depth-holes"):
        r = run_condition(cap, cond, args.seed)
        print(f"\n== {cond} (tracker valid on {100 * r['valid_frac']:.0f}% of frames)")
        print(
            "VDF error mm   "
            + "  ".join(f"{n}: p50 {r['p50_' + n]:.3f} p95 {r['p95_' + n]:.3f}" for n in ("dxL", "dzL", "dxR", "dzR"))
        )
        print(
            f"contact c_t>0.5: precision {r['precision']:.3f} recall {r['recall']:.3f} F1 {r['f1']:.3f} "
            f"delay {r['delay_frames']:.2f} frames | oracle F1 {r['oracle_f1']:.3f} "
            f"delay {r['oracle_delay_frames']:.2f}"
        )
        if "episodes_hidden" in r:
            print(
                f"  by what the occluder leaves in view during contact: "
                f"{r['episodes_seen']:.0f} episodes with a finger >= {100 * HIDDEN_BELOW:.0f}% visible: "
                f"precision {r['seen_precision']:.3f} recall {r['seen_recall']:.3f} F1 {r['seen_f1']:.3f}; "
                f"{r['episodes_hidden']:.0f} with both fingers hidden: recall {r['hidden_recall']:.3f}"
            )
    print("\ngoals: VDF p95 <= 1.0 mm; F1 >= 0.95; delay <= 2 frames; F1 >= 0.9 occluded (30% of the view)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
