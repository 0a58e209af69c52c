"""``vista-rt train``: train a policy variant on recorded demonstrations.

    vista-rt train --task T --variant V --dataset PATH [--demos 20] [--seed S] [--steps N]
                   [--out DIR] [--resume] [--batch-size B] [--device cpu|cuda] [--no-progress]

The observation and action windows come from the configuration (``policy.n_obs_steps``,
``policy.n_action_steps``, ``perception.horizon``), the cloud and VDF sizes from the dataset.
Exit codes: 0 trained, 2 bad input (missing dataset, another task's dataset, a variant needing a
key the dataset lacks, more demonstrations than episodes, an existing checkpoint without
``--resume``/``--overwrite``...; nothing is written), 130 interrupted (the last periodic
checkpoint can be resumed). Multi-GPU: ``torchrun --nproc-per-node G -m vista_rt.cli train ...``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vista_rt.argtypes import non_negative_int, positive_float, positive_int, ratio
from vista_rt.policy.variants import VARIANTS

if TYPE_CHECKING:
    from vista_rt.config import Config
    from vista_rt.console import Console

EXIT_OK = 0
EXIT_USAGE = 2
TASKS = ("grasping", "cap-unscrewing", "calligraphy")
# 6000 steps at 3e-4: about 25 min on 2 cores, 64 epochs of 20 grasping demonstrations (the
# shipped checkpoints' recipe). Not shown better than 2000 at 1e-4 in closed loop: see README.
DEFAULT_STEPS = 6000
DEFAULT_LR = 3e-4
DEFAULT_BATCH = 32
PRESETS = ("fast", "mid", "simple-dp3")  # = vista_rt.policy.model.PRESETS (tested; kept here so --help needs no torch)


def add_train_parser(subparsers: Any, **parser_kwargs: Any) -> argparse.ArgumentParser:
    """Add the ``train`` command to an argparse subparsers object (extra kwargs go to add_parser)."""
    text = "train a policy variant (DP3 backbone, VISTA deformation branch) on recorded demonstrations"
    p: argparse.ArgumentParser = subparsers.add_parser("train", help=text, description=text, **parser_kwargs)
    p.add_argument("--task", choices=TASKS, required=True, help="task the demonstrations are of")
    p.add_argument("--variant", choices=tuple(VARIANTS), default="vista", help="policy variant (default vista)")
    p.add_argument("--dataset", type=Path, required=True, metavar="PATH", help="dataset written by 'vista-rt record'")
    p.add_argument(
        "--demos", type=positive_int, metavar="K", help="train on the first K episodes (default 20, or all if fewer)"
    )
    p.add_argument(
        "--seed",
        type=non_negative_int,
        metavar="S",
        help="seed of the split, initialisation and sampling (default: seed)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=DEFAULT_STEPS,
        metavar="N",
        help=f"optimiser steps (default {DEFAULT_STEPS})",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=DEFAULT_BATCH,
        metavar="B",
        help=f"per-process batch (default {DEFAULT_BATCH})",
    )
    p.add_argument("--out", type=Path, metavar="DIR", help="checkpoint directory (default runs/train/<task>-<variant>)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out up to --steps")
    p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint in --out")
    p.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available, else cpu")
    p.add_argument("--preset", choices=PRESETS, default="fast", help="model size preset (default fast)")
    p.add_argument("--color", action="store_true", help="feed the clouds' rgb to the point encoders (default xyz)")
    p.add_argument("--lr", type=positive_float, default=DEFAULT_LR, help=f"peak learning rate (default {DEFAULT_LR:g})")
    p.add_argument("--val-ratio", type=ratio, default=0.1, help="share of episodes held out (default 0.1)")
    p.add_argument(
        "--val-every", type=positive_int, default=250, metavar="N", help="validate + checkpoint every N steps"
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        metavar="N",
        help="torch CPU threads (default one per core; on a machine busy with other work 1 is often much faster)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def train_config_updates(args: argparse.Namespace) -> dict[str, Any]:
    """The config keys the ``train`` options set (for ``configio.load_config(updates=...)``)."""
    updates: dict[str, Any] = {"task.name": args.task}
    if args.seed is not None:
        updates["seed"] = args.seed
    return updates


def cmd_train(args: argparse.Namespace, cfg: Config, console: Console) -> int:
    from vista_rt.learning.checkpoint import CheckpointError
    from vista_rt.learning.data import DatasetError
    from vista_rt.learning.trainer import TrainConfig, TrainError, train

    out = args.out if args.out is not None else Path("runs") / "train" / f"{args.task}-{args.variant}"
    model: dict[str, Any] = {
        "n_obs_steps": cfg.policy.n_obs_steps,
        "n_action_steps": cfg.policy.n_action_steps,
        "vdf_horizon": cfg.perception.horizon,
    }
    if args.color:
        model["cloud_channels"] = 6
    try:
        tc = TrainConfig(
            task=args.task,
            variant=args.variant,
            dataset=args.dataset,
            out=out,
            demos=args.demos,
            seed=cfg.seed,
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            val_ratio=args.val_ratio,
            val_every=args.val_every,
            resume=args.resume,
            overwrite=args.overwrite,
            device=args.device,
            progress=not args.no_progress,
            threads=args.threads,
            preset=args.preset,
            model=model,
        )
    except ValueError as exc:
        console.error(" ".join(str(exc).split()))
        return EXIT_USAGE
    try:
        result = train(tc)
    except (TrainError, DatasetError, CheckpointError) as exc:
        console.error(" ".join(str(exc).split()))
        return EXIT_USAGE
    if not result.main:
        return EXIT_OK
    val = "-" if result.val_loss is None else f"{result.val_loss:.4f}"
    console.line(
        f"trained {args.task}/{args.variant} to step {result.step} in {result.wall_s:.0f} s "
        f"(train loss {result.train_loss:.4f}, val loss {val}) -> {result.checkpoint}"
    )
    return EXIT_OK
