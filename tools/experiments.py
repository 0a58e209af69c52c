#!/usr/bin/env python3
"""The paper's experiments in simulation: datasets, training, ``vista-rt eval`` runs, report.

Every experiment is data (:data:`EXPERIMENTS`): which datasets train which policy variants, and
which test sets (objects, disturbances) each trained policy is evaluated on, with the same seeds
for every method so that the comparison is paired. Three steps, each resumable (finished work
is found on disk and skipped):

    tools/experiments.py datasets                  # record the expert demonstrations (vista-rt record)
    tools/experiments.py run grasp-single ...      # train what is missing, then evaluate (vista-rt train / eval)
    tools/experiments.py report                    # tables (JSON + Markdown) and plots under results/

``run`` takes ``--trials`` (episodes per configuration; by default the experiment's own count:
10, the paper's, 40 for the model-size reference and 80 for its extension on seeds 5040..),
``--steps`` and ``--lr`` (the training recipe, by default ``vista-rt train``'s: 6000 steps at
3e-4). Checkpoints are named by recipe, and an evaluation is redone when the checkpoint it was
made with is not the one the recipe names or has been trained again since. Evaluation uses the
simulator's oracle VDF, the perception the datasets were recorded with, so that a comparison
isolates the policy.
``report`` also computes the VDF dispersion during contact per method (from the evaluation
recordings' perception streams) and the feature cosine-similarity analysis (from the trained
checkpoints on dataset frames).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vista_rt.learning.train_cli import DEFAULT_LR, DEFAULT_STEPS, PRESETS
from vista_rt.policy.variants import get_variant

ROOT = Path(__file__).resolve().parents[1]
VISTA_RT = [sys.executable, "-m", "vista_rt.cli"]
SEED = 5000  # base seed of every evaluation (episode i: SEED + i), the same for every method


@dataclass(frozen=True)
class Dataset:
    name: str
    task: str
    objects: str
    episodes: int
    seed: int
    settings: tuple[str, ...] = ()  # extra --set overrides (the tactile pad for tdf-dm)

    def record_args(self, data: Path) -> list[str]:
        return [
            "--set", "perception.mode=oracle",
            *(a for kv in self.settings for a in ("--set", kv)),
            "record", "--task", self.task, "--objects", self.objects, "--episodes", str(self.episodes),
            "--seed", str(self.seed), "--out", str(data / self.name), "--no-images", "--points", "512",
            "--wrist-points", "256", "--no-progress", "--log-level", "warning",
        ]  # fmt: skip


DATASETS = {
    d.name: d
    for d in (
        Dataset("grasping-multi", "grasping", "seen", 40, 10000),
        Dataset("grasping-4cm", "grasping", "box-4cm", 20, 20000),
        Dataset("grasping-multi-tactile", "grasping", "seen", 20, 10000, ("hal.cameras.tactile.backend=sim",)),
        Dataset("calligraphy", "calligraphy", "seen", 40, 30000),
        Dataset("cap-multi", "cap-unscrewing", "seen", 40, 40000),
        Dataset("cap-2cm", "cap-unscrewing", "cap-2cm", 20, 50000),
        Dataset("cap-6cm", "cap-unscrewing", "cap-6cm", 20, 60000),
    )
}


@dataclass(frozen=True)
class Train:
    label: str  # method name in the tables (dp3-wrist-40 = dp3-wrist trained on 40 demos)
    variant: str
    dataset: str
    demos: int = 20
    preset: str = "fast"  # model size (vista-rt train --preset): "fast", "mid", "simple-dp3" (the reference)
    # config overrides for the evaluation only (--set KEY=VALUE), e.g. the DDIM step count; rows
    # that differ only here share one checkpoint
    inference: tuple[str, ...] = ()


@dataclass(frozen=True)
class Test:
    name: str
    objects: str  # vista-rt eval --objects
    disturbance: str | None = None


@dataclass(frozen=True)
class Experiment:
    key: str
    title: str
    task: str
    trains: tuple[Train, ...]
    tests: tuple[Test, ...]
    paper: str  # what the paper reports, for the comparison in the report
    metrics: tuple[str, ...] = ("SR",)
    record: bool = False  # keep the episodes' perception streams (VDF dispersion analysis)
    trials: int = 10  # episodes per configuration unless ``run --trials`` says otherwise
    seed: int = SEED  # first episode's seed (episode i: seed + i), the same for every method


# the reference-size weights at 3 DDIM steps with the UNet step compiled: the shipped grasping
# checkpoint's setting (vista_rt/policy/checkpoints/grasping-vista.*, policy.compile: true)
REFERENCE_SIZE_3_STEPS = Train(
    "vista-simple-dp3-3steps", "vista", "grasping-multi", preset="simple-dp3",
    inference=("policy.inference_steps=3", "policy.compile=true"),
)  # fmt: skip


def _trains(dataset: str, variants: Sequence[str], demos: int = 20) -> tuple[Train, ...]:
    return tuple(Train(v, v, dataset, demos) for v in variants)


ALL_VARIANTS = ("vista", "dp3", "dp3-wrist", "vista-abs", "dp3-wrist-abs", "vista-cat", "vista-mlp", "tdf-dm")
GRASP_UNSEEN = "unseen"

EXPERIMENTS = {
    e.key: e
    for e in (
        Experiment(
            "grasp-single",
            "Single-object training (4 cm box), tested on the seen width and unseen widths (OOD scale x action space)",
            "grasping",
            _trains("grasping-4cm", ("vista", "vista-abs", "dp3-wrist", "dp3-wrist-abs")),
            (Test("seen-4cm", "box-4cm"), Test("unseen-widths", "box-1cm,box-1.5cm,box-2cm,box-3cm,box-5cm,box-6cm")),
            "VISTA 100% SR on every width; DP3-Wrist 0% below 4 cm (closes to the training width, lifts empty); "
            "absolute-action variants fail to extrapolate",
            ("SR", "FR", "damage"),
        ),
        Experiment(
            "grasp-multi",
            "Multi-object training (1.5, 2, 3, 4, 6 cm), tested on seen and unseen objects; all variants",
            "grasping",
            (
                *_trains("grasping-multi", [v for v in ALL_VARIANTS if v != "tdf-dm"]),
                Train("tdf-dm", "tdf-dm", "grasping-multi-tactile"),
                Train("dp3-wrist-40", "dp3-wrist", "grasping-multi", 40),
            ),
            (Test("seen", "seen"), Test("unseen", GRASP_UNSEEN)),
            "VISTA 100% SR, 0 drops; DP3-Wrist fails on 1.5/2 cm and over-grips large objects; "
            "DP3-Wrist-40 better than DP3-Wrist but below VISTA with 20 demos",
            ("SR", "FR", "damage"),
            record=True,
        ),
        Experiment(
            "cap-boundary",
            "Cap unscrewing, boundary-scale training (2 cm only / 6 cm only), tested on every cap",
            "cap-unscrewing",
            (
                Train("vista@2cm", "vista", "cap-2cm"),
                Train("dp3-wrist@2cm", "dp3-wrist", "cap-2cm"),
                Train("vista@6cm", "vista", "cap-6cm"),
                Train("dp3-wrist@6cm", "dp3-wrist", "cap-6cm"),
            ),
            (Test("all-caps", "all"),),
            "min-scale: DP3-Wrist 1/5 at the training scale, over-grips 5-6 cm; max-scale: DP3-Wrist fails on "
            "2-3 cm; VISTA substantially higher SR in both",
            ("SR", "DR"),
        ),
        Experiment(
            "cap-multi",
            "Cap unscrewing, multi-object training (2, 3, 4, 6 cm), tested on seen and unseen (5 cm) caps",
            "cap-unscrewing",
            _trains("cap-multi", ("vista", "dp3-wrist")),
            (Test("seen", "seen"), Test("unseen", "unseen")),
            "VISTA higher SR and lower DR than DP3-Wrist",
            ("SR", "DR"),
            record=True,
        ),
        Experiment(
            "calligraphy",
            "Calligraphy: HSR, WSR, stroke length / width / SQI on the training platforms and the low out-of-range one",
            "calligraphy",
            (
                *_trains("calligraphy", ("vista", "dp3", "dp3-wrist")),
                Train("dp3-wrist-40", "dp3-wrist", "calligraphy", 40),
            ),
            (Test("seen", "seen"), Test("out-of-range", "unseen")),
            "VISTA best HSR/WSR and SQI close to the expert; DP3 skips tool retrieval; DP3-Wrist oscillates "
            "above the paper (dot-like strokes); DP3-Wrist-40 still below VISTA",
            ("HSR", "WSR", "length (mm)", "width (mm)", "SQI"),
            record=True,
        ),
        Experiment(
            "reference",
            "Inference size: vista at the default training size (UNet 64/128/256, 5 DDIM steps), a middle size "
            "(96/192/320, 5 DDIM steps) and the Simple DP3 size at 3 DDIM steps with the compiled UNet step (the "
            "shipped grasping setting) against the reference setting: the Simple DP3 size (128/256/384) at 10 DDIM "
            "steps; same data and recipe",
            "grasping",
            (
                Train("vista", "vista", "grasping-multi"),
                Train("vista-mid", "vista", "grasping-multi", preset="mid"),
                Train("vista-simple-dp3", "vista", "grasping-multi", preset="simple-dp3"),
                REFERENCE_SIZE_3_STEPS,
            ),
            (Test("seen", "seen"),),
            "(not in the paper) the issue's goal: p50 <= 40 ms / p99 <= 50 ms at a success rate no lower than with "
            "the reference setting",
            ("SR", "FR", "damage"),
            trials=40,  # a success-rate comparison between two sizes of one policy needs more than 10
        ),
        Experiment(
            "reference-more",
            "Inference setting on 80 more seeds (5040-5119): the reference-size vista at 3 DDIM steps with the "
            "compiled UNet step (the shipped grasping setting) against the reference setting (10 DDIM steps)",
            "grasping",
            (Train("vista-simple-dp3", "vista", "grasping-multi", preset="simple-dp3"), REFERENCE_SIZE_3_STEPS),
            (Test("seen", "seen"),),
            "(not in the paper) the reference experiment's comparison on a larger sample",
            ("SR", "FR", "damage"),
            trials=80,
            seed=SEED + 40,
        ),
        Experiment(
            "robustness",
            "Robustness: knock-back re-grasp (grasping) and online platform-height change (calligraphy)",
            "grasping",
            (
                Train("vista", "vista", "grasping-multi"),
                Train("dp3-wrist", "dp3-wrist", "grasping-multi"),
            ),
            (Test("knock", "seen", "knock"),),
            "VISTA re-grasps in 4/5 trials; DP3-Wrist 0/5 (keeps lifting as if holding the object)",
            ("SR", "re-grasps"),
        ),
        Experiment(
            "robustness-calligraphy",
            "Robustness: platform height changed online while writing",
            "calligraphy",
            (Train("vista", "vista", "calligraphy"), Train("dp3-wrist", "dp3-wrist", "calligraphy")),
            (Test("platform-shift", "seen", "platform-shift"),),
            "VISTA adapts to the height change; baselines press or lose contact",
            ("HSR", "WSR", "SQI"),
        ),
    )
}


# --------------------------------------------------------------------------- running commands


def _run(cmd: list[str], log_path: Path) -> None:
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    t0 = time.monotonic()
    shown = ["vista-rt", *cmd[3:]] if cmd[:3] == VISTA_RT else cmd
    print("$ " + " ".join(shown), flush=True)
    with open(log_path, "w", encoding="utf-8") as log:
        rc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, check=False).returncode
    tail = log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-1:] or [""]
    print(f"  -> exit {rc} in {time.monotonic() - t0:.0f} s: {tail[0][:160]}", flush=True)
    if rc != 0:
        raise SystemExit(f"command failed (exit {rc}); see {log_path}")


@dataclass(frozen=True)
class Recipe:
    """How every policy of a run is trained."""

    steps: int = DEFAULT_STEPS
    lr: float = DEFAULT_LR
    seed: int = 0
    threads: int = 2


def checkpoint_dir(out: Path, exp: Experiment, tr: Train, recipe: Recipe) -> Path:
    # checkpoints are shared between experiments that train the same thing the same way; the
    # learning rate is in the name unless it is the first recipe's 1e-4 (those names predate it)
    size = "" if tr.preset == "fast" else f"-{tr.preset}"
    slug = f"{DATASETS[tr.dataset].task}-{tr.dataset}-{tr.variant}{size}-d{tr.demos}-s{recipe.steps}"
    if recipe.lr != 1e-4:
        slug += f"-lr{recipe.lr:g}"
    return out / "checkpoints" / slug


def eval_name(tr: Train, test: Test) -> str:
    return f"{tr.label.replace('@', '-at-')}--{test.name}"


def recorded_episodes(path: Path) -> int:
    """Complete episodes in the dataset at ``path`` (0 when there is none). A recording stopped
    hard (a killed session) leaves a dataset with its metadata but fewer episodes than asked."""
    from vista_rt.recording import RecordingError, open_dataset

    if not (path / "meta").is_dir():
        return 0
    try:
        return int(open_dataset(path).episode_ends.size)
    except (RecordingError, OSError, KeyError, ValueError):
        return 0


def train(exp: Experiment, tr: Train, out: Path, data: Path, recipe: Recipe) -> Path:
    steps = recipe.steps
    ckpt = checkpoint_dir(out, exp, tr, recipe)
    if any(ckpt.glob("*.json")) and any(ckpt.glob("*.safetensors")):
        meta = json.loads(next(p for p in ckpt.glob("*.json")).read_text())
        if int(meta.get("train", {}).get("step", meta.get("step", steps))) >= steps or meta.get("complete", True):
            return ckpt
    ds = data / tr.dataset
    have = recorded_episodes(ds)
    if have < tr.demos:
        what = "is missing" if not ds.is_dir() else f"has {have} complete episodes, {tr.demos} are needed"
        raise SystemExit(f"dataset {ds} {what}: run `tools/experiments.py datasets --data {data}` first")
    cmd = [
        *VISTA_RT, "train", "--task", DATASETS[tr.dataset].task, "--variant", tr.variant, "--dataset", str(ds),
        "--demos", str(tr.demos), "--seed", str(recipe.seed), "--steps", str(steps), "--lr", f"{recipe.lr:g}",
        "--out", str(ckpt), "--no-progress", "--overwrite", "--threads", str(recipe.threads),
        "--preset", tr.preset,
    ]  # fmt: skip
    _run(cmd, out / "logs" / f"train-{ckpt.name}.log")
    return ckpt


def evaluation_is_current(res: Path, ckpt: Path, trials: int) -> bool:
    """Whether ``res`` (a ``vista-rt eval`` results.json) is a finished evaluation of at least
    ``trials`` episodes made with the checkpoint in ``ckpt`` as it is now: same checkpoint name,
    and not older than its weights (a checkpoint trained again under the same name, after its
    directory was removed, makes the evaluation stale)."""
    done = _load(res)
    if done is None:
        return False
    same = str(done.get("policy", "")).endswith(f"({ckpt.name})")
    if not (done.get("complete") and int(done.get("episodes", 0)) >= trials and same):
        return False
    weights = [p.stat().st_mtime for p in ckpt.glob("*.safetensors")]
    return not weights or res.stat().st_mtime >= max(weights)


def evaluate(exp: Experiment, tr: Train, test: Test, ckpt: Path, out: Path, trials: int) -> Path:
    name = eval_name(tr, test)
    res = out / exp.key / name / "results.json"
    if evaluation_is_current(res, ckpt, trials):
        return res
    cmd = [
        *VISTA_RT, "--log-level", "warning", "--set", "perception.mode=oracle",
        "--set", f"policy.checkpoint={ckpt}",
    ]  # fmt: skip
    for override in tr.inference:
        cmd += ["--set", override]
    spec = get_variant(tr.variant)
    # The wrist camera stays configured for every variant, read or not: its body and bracket are
    # part of the simulated gripper, seen in the global cloud the demonstrations were recorded
    # with (without them vista's success on the seen objects fell from 70 % to 20 %).
    if spec.tactile:
        cmd += ["--set", "hal.cameras.tactile.backend=sim"]
    cmd += [
        "eval", "--task", exp.task, "--policy", tr.variant, "--objects", test.objects, "--episodes", str(trials),
        "--seed", str(exp.seed), "--out", str(out / exp.key), "--name", name, "--no-progress",
    ]  # fmt: skip
    if test.disturbance:
        cmd += ["--disturbance", test.disturbance]
    if exp.record:
        runs = out / exp.key / name / "runs"
        cmd[len(VISTA_RT) :] = [
            "--set", f"recorder.out_dir={runs}", "--set", "recorder.cameras=[]", *cmd[len(VISTA_RT) :], "--record",
        ]  # fmt: skip
    _run(cmd, out / "logs" / f"eval-{exp.key}-{name}.log")
    return res


# --------------------------------------------------------------------------- report


def _load(path: Path) -> dict[str, Any] | None:
    try:
        data: dict[str, Any] = json.loads(path.read_text())
        return data
    except (OSError, ValueError):
        return None


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 else f"{v:.2f}"
    return str(v)


def _recipe_of(res: dict[str, Any]) -> str:
    """The training recipe in a result's checkpoint name (``...-s6000-lr0.0003`` -> ``6000 @ 3e-04``)."""
    name = str(res.get("policy", "")).rpartition("(")[2].rstrip(")")
    steps, lr = "?", "1e-04"
    for part in name.split("-"):
        if part[:1] == "s" and part[1:].isdigit():
            steps = part[1:]
        elif part.startswith("lr"):
            lr = f"{float(part[2:]):.0e}"
    size = next((f", {p} size" for p in PRESETS if p != "fast" and f"-{p}-" in name), "")
    return f"{steps} @ {lr}{size}"


def experiment_table(exp: Experiment, out: Path) -> tuple[list[str], list[list[str]], dict[str, Any]]:
    headers = ["method", "trained", "test", "n", *exp.metrics]
    rows: list[list[str]] = []
    data: dict[str, Any] = {}
    for tr in exp.trains:
        for test in exp.tests:
            res = _load(out / exp.key / eval_name(tr, test) / "results.json")
            if res is None:
                continue
            summ = res["summary"]["all"]
            data.setdefault(tr.label, {})[test.name] = summ
            n = str(summ.get("n", ""))
            if summ.get("invalid"):
                n += f" ({summ['invalid']} invalid: the simulation diverged)"
            rows.append([tr.label, _recipe_of(res), test.name, n] + [_cell(summ.get(m)) for m in exp.metrics])
    return headers, rows, data


def _md(headers: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def contact_energy(exp: Experiment, tr: Train, test: Test, out: Path, threshold: float = 0.5) -> np.ndarray:
    """E_spatial (mm) of every perception frame with c_t >= threshold, over the recorded episodes."""
    from vista_rt.recording.reader import open_recording

    runs = out / exp.key / eval_name(tr, test) / "runs"
    values: list[np.ndarray] = []
    for run in sorted(runs.glob("*")) if runs.is_dir() else []:
        try:
            rec = open_recording(run)
        except (OSError, ValueError):
            continue
        for ep in rec.episodes:
            try:
                per = ep.stream("perception")
            except KeyError:
                continue
            c = np.asarray(per["c_t"], dtype=np.float64)
            e = np.asarray(per["energy"], dtype=np.float64) * 1000.0
            values.append(e[c >= threshold])
    return np.concatenate(values) if values else np.zeros(0)


def _plot_bars(exp: Experiment, data: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = exp.metrics[0]
    labels = [tr.label for tr in exp.trains if tr.label in data]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(labels) * len(exp.tests)), 3.2))
    width = 0.8 / max(1, len(exp.tests))
    x = np.arange(len(labels))
    for k, test in enumerate(exp.tests):
        vals = [float(data[lb].get(test.name, {}).get(metric) or 0.0) for lb in labels]
        ax.bar(x + k * width, vals, width, label=test.name)
    ax.set_xticks(x + width * (len(exp.tests) - 1) / 2, labels, rotation=20, ha="right")
    ax.set_ylabel(f"{metric} (%)" if metric in ("SR", "FR", "DR", "HSR", "WSR", "damage") else metric)
    ax.set_title(exp.key)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_box(groups: dict[str, np.ndarray], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [k for k, v in groups.items() if v.size]
    fig, ax = plt.subplots(figsize=(max(4.0, 1.0 * len(names)), 3.2))
    ax.boxplot([groups[n] for n in names], showfliers=False)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=20, ha="right")
    ax.set_ylabel("E_spatial during contact (mm)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _previous_summary(out: Path) -> dict[str, Any]:
    prev = _load(out / "summary.json")
    return prev if isinstance(prev, dict) else {}


def dispersion_section(
    exp: Experiment, out: Path, previous: dict[str, Any]
) -> tuple[list[str], dict[str, Any], list[str]]:
    """E_spatial during contact per method. Per-frame values come from the evaluation recordings
    (``runs/``, not committed) and are kept in ``vdf_contact/<method>.npy`` (committed), so a later
    report on a machine without the recordings still has them; a method with neither keeps the
    statistics of the previous report (``summary.json``), marked as such. The box plot is redrawn
    only when it would show every method the previous one showed. Returns the report lines, the
    statistics per method and the methods the box plot shows."""
    cache = out / exp.key / "vdf_contact"
    prev_exp = previous.get(exp.key, {}) if isinstance(previous.get(exp.key), dict) else {}
    prev_stats: dict[str, Any] = prev_exp.get("vdf_contact", {}) or {}
    stats: dict[str, Any] = {}
    groups: dict[str, np.ndarray] = {}
    for tr in exp.trains:
        v = np.concatenate([contact_energy(exp, tr, t, out) for t in exp.tests])
        npy = cache / f"{tr.label}.npy"
        if v.size:
            cache.mkdir(parents=True, exist_ok=True)
            np.save(npy, v.astype(np.float32))
        elif npy.is_file():
            v = np.load(npy).astype(np.float64)
        if v.size:
            groups[tr.label] = v
            stats[tr.label] = {
                "frames": int(v.size),
                "median_mm": float(np.median(v)),
                "iqr_mm": float(np.subtract(*np.percentile(v, [75, 25]))),
                "std_mm": float(np.std(v)),
            }
        elif tr.label in prev_stats:
            stats[tr.label] = {**prev_stats[tr.label], "from_previous_report": True}
    if not stats:
        return [], {}, []
    png = out / exp.key / "vdf_dispersion.png"
    shown_before = list(prev_exp.get("vdf_plot", prev_stats))
    if png.is_file() and not set(shown_before) <= set(groups):
        shown = [k for k in shown_before if k in stats]
    else:
        _plot_box(groups, png, f"{exp.key}: VDF energy during contact")
        shown = list(groups)
    rows = []
    for k, s in stats.items():
        name = f"{k} (previous report)" if s.get("from_previous_report") else k
        rows.append([name, str(s["frames"]), f"{s['median_mm']:.2f}", f"{s['iqr_mm']:.2f}", f"{s['std_mm']:.2f}"])
    lines = [
        "",
        "### VDF during contact (c_t >= 0.5), per method",
        "",
        *_md(["method", "frames", "median (mm)", "IQR (mm)", "std (mm)"], rows),
        "",
        "![VDF dispersion](vdf_dispersion.png)",
        "",
        f"Box plot: {', '.join(shown)}.",
    ]
    return lines, stats, shown


def _contact_frames(path: Path, demos: int) -> list[tuple[int, int, str]]:
    """(episode, first row with c_t >= 0.5 relative to the episode start, variant) of the first
    ``demos`` episodes whose first contact has 3 frames before and 6 after it."""
    from vista_rt.record import open_demonstrations

    ds = open_demonstrations(path)
    c = np.asarray(ds.array("c_t")[:])
    ends = np.asarray(ds.episode_ends[:demos], dtype=np.int64)
    episodes: list[dict[str, Any]] = list(ds.attrs.get("episodes", []))  # type: ignore[arg-type]
    variants = [str(v.get("variant", "")) for v in episodes]
    out: list[tuple[int, int, str]] = []
    start = 0
    for e, end in enumerate(ends.tolist()):
        hit = np.flatnonzero(c[start:end] >= 0.5)
        if hit.size and 3 <= hit[0] < (end - start) - 6:
            out.append((e, int(hit[0]), variants[e] if e < len(variants) else str(e)))
        start = end
    return out


def _similarity_lines(result: dict[str, Any]) -> list[str]:
    lines = ["", "## Feature similarity (grasp-multi checkpoints, grasping-multi demonstrations)", ""]
    for key, r in result.items():
        prev = r.get("from_previous_report")
        note = " (from the previous report: the checkpoint is not on this machine)" if prev else ""
        if key.endswith("_around_contact"):
            label, branch = key.removesuffix("_around_contact").split("_", 1)
            names = [f"{d:+d}" for d in r["frames_from_contact"]]
            lines += [
                f"`{label}` {branch} feature, frames relative to first contact (c_t >= 0.5), "
                f"episode {r['episode']}{note}:",
                "",
            ]
        else:
            names = list(r["variants"])
            lines += [f"`vista` deformation feature 5 frames after first contact, one episode per object{note}:", ""]
        cells = [[n, *(f"{x:.2f}" for x in row)] for n, row in zip(names, r["cosine"], strict=True)]
        lines += [*_md(["", *names], cells), ""]
    return lines if result else []


def feature_similarity(
    out: Path, data: Path, recipe: Recipe, previous: dict[str, Any] | None = None
) -> tuple[list[str], dict[str, Any]]:
    """Cosine similarity of the encoders' features over six frames of a demonstration around its
    first contact (3 before, 3 after): ``vista``'s gated deformation feature and ``dp3``'s point
    cloud feature (the paper's block-diagonal analysis), plus ``vista``'s deformation feature of
    different objects, each in contact (its cross-object invariance). A matrix whose checkpoint
    or dataset is not on this machine keeps the previous report's values, marked as such."""
    import torch

    from vista_rt.learning.checkpoint import load_checkpoint
    from vista_rt.learning.data import SequenceSampler, load_demonstrations

    exp = EXPERIMENTS["grasp-multi"]
    result: dict[str, Any] = {}
    contact = _contact_frames(data / "grasping-multi", 20) if (data / "grasping-multi").is_dir() else []
    for label, branch in (("vista", "deformation"), ("dp3", "vision")) if contact else ():
        ep0, k0, _ = contact[0]
        rows = [k0 - 3, k0 - 2, k0 - 1, k0 + 1, k0 + 3, k0 + 5]
        tr = next(t for t in exp.trains if t.label == label)
        ckpt = checkpoint_dir(out, exp, tr, recipe)
        if not any(ckpt.glob("*.json")):
            continue
        model, _meta = load_checkpoint(ckpt)
        demos = load_demonstrations(data / tr.dataset, model.spec, demos=tr.demos)
        samplers: dict[int, SequenceSampler] = {}

        def feature(e: int, i: int, m: Any = model, br: str = branch, d: Any = demos, sam: Any = samplers) -> Any:
            if e not in sam:
                sam[e] = SequenceSampler(
                    d, [e], m.spec, horizon=m.horizon, n_obs_steps=m.n_obs_steps,
                    vdf_horizon=m.vdf_horizon, cloud_channels=m.config.cloud_channels,
                )  # fmt: skip
            batch = {k: v for k, v in sam[e].torch_batch([i], "cpu").items() if k != "action"}
            with torch.no_grad():
                f = getattr(m.encode_parts(batch), br)
            return f[0].flatten()

        f = torch.stack([feature(ep0, r) for r in rows])
        f = f / f.norm(dim=1, keepdim=True).clamp_min(1e-12)
        sim = (f @ f.T).numpy()
        result[f"{label}_{branch}_around_contact"] = {
            "episode": ep0,
            "frames_from_contact": [r - k0 for r in rows],
            "cosine": sim.round(3).tolist(),
        }
        if label == "vista":
            picked: dict[str, tuple[int, int]] = {}
            for e, k, v in contact:
                picked.setdefault(v, (e, k))
            objs = sorted(picked)
            fv = torch.stack([feature(picked[v][0], picked[v][1] + 5) for v in objs])
            fv = fv / fv.norm(dim=1, keepdim=True).clamp_min(1e-12)
            simv = (fv @ fv.T).numpy()
            result["vista_deformation_across_objects"] = {"variants": objs, "cosine": simv.round(3).tolist()}
    for key, r in ((previous or {}).get("feature_similarity") or {}).items():
        if key not in result and isinstance(r, dict):
            result[key] = {**r, "from_previous_report": True}
    return _similarity_lines(result), result


def report(out: Path, data: Path, recipe: Recipe) -> Path:
    lines = [
        "# The paper's experiments in simulation",
        "",
        "Generated by `tools/experiments.py report` from the evaluation results under this directory;",
        "each configuration's `results.json` / `results.md` were written by `vista-rt eval`.",
        f"Seeds {SEED}.. for every method (paired; reference-more: {SEED + 40}..), oracle VDF, lockstep simulation.",
        "",
    ]
    summary: dict[str, Any] = {}
    previous = _previous_summary(out)
    for exp in EXPERIMENTS.values():
        headers, rows, table = experiment_table(exp, out)
        if not rows:
            continue
        (out / exp.key).mkdir(parents=True, exist_ok=True)
        _plot_bars(exp, table, out / exp.key / "summary.png")
        exp_lines = [f"## {exp.key}: {exp.title}", "", *_md(headers, rows), "", f"Paper: {exp.paper}.", ""]
        exp_lines += [f"![{exp.key}]({exp.key}/summary.png)", ""]
        disp_lines, disp, plot = dispersion_section(exp, out, previous) if exp.record else ([], {}, [])
        exp_lines += [ln.replace("](vdf", f"]({exp.key}/vdf") for ln in disp_lines]
        cmd = f"tools/experiments.py run {exp.key} && tools/experiments.py report"
        exp_lines += ["", f"Regenerate: `{cmd}`", ""]
        lines += exp_lines
        summary[exp.key] = {"title": exp.title, "results": table, "vdf_contact": disp, "paper": exp.paper}
        if plot:
            summary[exp.key]["vdf_plot"] = plot
        (out / exp.key / "summary.md").write_text("\n".join(exp_lines) + "\n")
    sim_lines, sim = feature_similarity(out, data, recipe, previous)
    lines += sim_lines
    summary["feature_similarity"] = sim
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    path = out / "README.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("datasets", help="record the expert demonstration datasets that are missing")
    r = sub.add_parser("run", help="train what is missing and evaluate")
    r.add_argument("experiments", nargs="+", choices=[*EXPERIMENTS, "all"])
    r.add_argument(
        "--trials", type=int, default=None, help="episodes per configuration (default: the experiment's, 10, 40 or 80)"
    )
    r.add_argument("--only", nargs="*", default=None, metavar="LABEL", help="only these methods")
    r.add_argument("--threads", type=int, default=2, help="torch threads per training run (default 2)")
    rp = sub.add_parser("report", help="tables and plots from what has been evaluated")
    for p in (d, r, rp):
        p.add_argument("--data", type=Path, default=ROOT / "data", help="datasets directory (default ./data)")
        p.add_argument("--out", type=Path, default=ROOT / "results", help="results directory (default ./results)")
        p.add_argument(
            "--steps", type=int, default=DEFAULT_STEPS, help=f"optimiser steps per policy (default {DEFAULT_STEPS})"
        )
        p.add_argument("--lr", type=float, default=DEFAULT_LR, help=f"peak learning rate (default {DEFAULT_LR:g})")
        p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    args = ap.parse_args(argv)
    if getattr(args, "trials", None) is not None and args.trials < 1:
        ap.error(f"--trials must be at least 1, got {args.trials}")
    recipe = Recipe(args.steps, args.lr, args.seed, getattr(args, "threads", 2))
    if args.cmd == "datasets":
        for ds in DATASETS.values():
            path = args.data / ds.name
            have = recorded_episodes(path)
            if have >= ds.episodes:
                print(f"{ds.name}: present ({have} episodes)")
                continue
            cmd = [*VISTA_RT, *ds.record_args(args.data)]
            if path.exists():
                # an interrupted recording: recorded again beside it, replacing it once complete
                print(f"{ds.name}: {have} of {ds.episodes} episodes, recording it again")
                cmd.append("--overwrite")
            _run(cmd, args.out / "logs" / f"record-{ds.name}.log")
        return 0
    if args.cmd == "run":
        keys = list(EXPERIMENTS) if "all" in args.experiments else args.experiments
        for key in keys:
            exp = EXPERIMENTS[key]
            for tr in exp.trains:
                if args.only is not None and tr.label not in args.only:
                    continue
                ckpt = train(exp, tr, args.out, args.data, recipe)
                for test in exp.tests:
                    evaluate(exp, tr, test, ckpt, args.out, exp.trials if args.trials is None else args.trials)
        print(f"report: {report(args.out, args.data, recipe)}")
        return 0
    print(f"report: {report(args.out, args.data, recipe)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
