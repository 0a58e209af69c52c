"""Training a policy on recorded demonstrations.

AdamW (DP3: lr 1e-4, betas (0.95, 0.999), weight decay 1e-6), a cosine learning-rate schedule
after a linear warm-up, EMA weights (power 0.75) that are what a checkpoint ships, a validation
loss on held-out episodes every ``val_every`` steps (logged as ``train.validation``) and a
checkpoint written with it, a tqdm progress bar.

Determinism: the weights are initialised from ``seed``; each epoch's sample order comes from
``DistributedSampler(seed=seed).set_epoch(epoch)``; each step's diffusion noise and timesteps
come from a generator seeded by ``(seed, step, rank)``. A resumed run therefore continues
exactly as the uninterrupted one would. On CPU ``torch.use_deterministic_algorithms`` is on.

Multi-GPU / multi-machine: launch with ``torchrun``; with ``WORLD_SIZE > 1`` the process group
is initialised from the environment (NCCL on CUDA, Gloo on CPU), the model is wrapped in
``DistributedDataParallel``, each rank draws its share of every epoch through
``DistributedSampler``, and only rank 0 validates, logs and writes.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog
import torch
from torch.utils.data.distributed import DistributedSampler

from vista_rt.learning.checkpoint import (
    CheckpointMeta,
    checkpoint_files,
    load_train_state,
    read_meta,
    save_checkpoint,
    train_state_step,
)
from vista_rt.learning.data import Demonstrations, SequenceSampler, fit_stats, load_demonstrations, split_episodes
from vista_rt.learning.ema import EMA
from vista_rt.learning.train_cli import DEFAULT_LR, DEFAULT_STEPS
from vista_rt.policy.model import ModelConfig, PolicyModel, preset_config
from vista_rt.policy.variants import get_variant

log = structlog.get_logger(__name__)

DEFAULT_DEMOS = 20  # the paper trains on 20 demonstrations
VAL_SAMPLES = 256  # validation batches cover at most this many evenly spaced samples


class TrainError(ValueError):
    """Training cannot start with these inputs (one line)."""


@dataclass(frozen=True)
class TrainConfig:
    task: str
    variant: str
    dataset: Path
    out: Path  # checkpoint directory; files <task>-<variant>.{safetensors,json,train.safetensors}
    demos: int | None = None  # first K episodes (None: the first DEFAULT_DEMOS, or all if fewer)
    seed: int = 0
    steps: int = DEFAULT_STEPS
    batch_size: int = 32
    lr: float = DEFAULT_LR
    weight_decay: float = 1e-6
    warmup_steps: int | None = None  # None: min(500, steps // 10)
    ema_power: float = 0.75
    val_ratio: float = 0.1
    val_every: int = 250
    resume: bool = False
    overwrite: bool = False
    device: str | None = None  # None: cuda when available, else cpu
    threads: int | None = None  # torch intra-op threads (None: torch's default, one per core)
    progress: bool = True
    stop_at: int | None = None  # stop (with a checkpoint) after this step, as an interruption would
    preset: str = "fast"
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides (n_obs_steps, ...)

    def __post_init__(self) -> None:
        if self.stop_at is not None and self.stop_at < 1:
            raise ValueError(f"stop_at must be >= 1, got {self.stop_at}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        for name in ("steps", "batch_size", "val_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")

    @property
    def warmup(self) -> int:
        return self.warmup_steps if self.warmup_steps is not None else min(500, self.steps // 10)

    @property
    def stem(self) -> Path:
        return self.out / f"{self.task}-{self.variant}"


@dataclass
class TrainResult:
    checkpoint: Path  # the JSON
    step: int
    train_loss: float
    val_loss: float | None
    wall_s: float
    resumed_from: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    main: bool = True  # rank 0 (the one that validates and writes)


def lr_at(step: int, base: float, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if warmup > 0 and step < warmup:
        return base * (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return base * 0.5 * (1.0 + math.cos(math.pi * progress))


def step_seed(seed: int, step: int, rank: int = 0, stream: int = 0) -> int:
    """The generator seed of one training step (``stream`` 0) or validation batch (``stream`` 1)."""
    state = np.random.SeedSequence([seed, stream, step, rank]).generate_state(1, dtype=np.uint64)
    return int(state[0] >> np.uint64(1))


@dataclass
class _Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0
    initialised: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return _Dist(world, dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0")), True)


def resolve_device(requested: str | None) -> str:
    if requested is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if requested not in ("cpu", "cuda"):
        raise TrainError(f"--device must be cpu or cuda, got {requested!r}")
    if requested == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device is available to this torch build")
    return requested


def model_config_for(cfg: TrainConfig, demos: Demonstrations) -> ModelConfig:
    """The model config: the preset, the dataset's observation shapes, then ``cfg.model``."""
    a = demos.arrays
    shapes: dict[str, Any] = {
        "cloud_points": int(a["point_cloud"].shape[1]),
        "cloud_channels": 3,
    }
    if "wrist_point_cloud" in a:
        shapes["wrist_points"] = int(a["wrist_point_cloud"].shape[1])
    elif isinstance(demos.convert_options().get("wrist_points"), int):
        shapes["wrist_points"] = int(demos.convert_options()["wrist_points"])
    if "vdf" in a:
        shapes["vdf_points"] = int(a["vdf"].shape[1])
    if "tactile" in a:
        shapes["tactile_size"] = (int(a["tactile"].shape[1]), int(a["tactile"].shape[2]))
    merged = {**shapes, **cfg.model}
    if merged["cloud_channels"] > a["point_cloud"].shape[-1]:
        raise TrainError(
            f"model reads {merged['cloud_channels']} cloud channels, the dataset has {a['point_cloud'].shape[-1]}"
        )
    try:
        return preset_config(cfg.preset, **merged)
    except (TypeError, ValueError) as exc:
        raise TrainError(" ".join(str(exc).split())) from exc


def prepare(cfg: TrainConfig) -> tuple[Demonstrations, ModelConfig, str]:
    """Validate every input before anything is written; returns the data, model config, device."""
    spec = get_variant(cfg.variant)
    device = resolve_device(cfg.device)
    demos = load_demonstrations(cfg.dataset, spec, demos=cfg.demos, task=cfg.task, at_most=DEFAULT_DEMOS)
    mcfg = model_config_for(cfg, demos)
    weights, meta_path, train_path = checkpoint_files(cfg.stem)
    if cfg.out.exists() and not cfg.out.is_dir():
        raise TrainError(f"--out {cfg.out} exists and is not a directory")
    if cfg.resume:
        if not meta_path.is_file() or not train_path.is_file():
            raise TrainError(f"--resume: no checkpoint with training state at {cfg.stem} (*.json, *.train.safetensors)")
        meta = read_meta(cfg.stem)
        problems = []
        if meta.variant != cfg.variant or meta.task != cfg.task:
            problems.append(f"it is {meta.task}/{meta.variant}")
        if meta.dataset.get("hash") != demos.content_hash():
            problems.append("it was trained on other data (dataset hash differs)")
        if meta.model != mcfg:
            problems.append("its model config differs")
        for key in ("seed", "batch_size", "lr", "val_ratio", "weight_decay", "ema_power"):
            if key in meta.train and meta.train[key] != getattr(cfg, key):
                problems.append(f"its {key} {meta.train[key]} differs from {getattr(cfg, key)}")
        if problems:
            raise TrainError(f"--resume {meta_path}: " + "; ".join(problems))
        at = train_state_step(cfg.stem)
        if at >= cfg.steps:
            raise TrainError(f"--resume: the checkpoint is at step {at}, --steps {cfg.steps} asks for no more")
    elif (meta_path.exists() or weights.exists()) and not cfg.overwrite:
        raise TrainError(f"{meta_path} exists (pass --resume to continue it or --overwrite to replace it)")
    return demos, mcfg, device


def _validate(model: PolicyModel, sampler: SequenceSampler, batch_size: int, seed: int, device: str) -> float | None:
    if len(sampler) == 0:
        return None
    n = min(len(sampler), VAL_SAMPLES)
    idx = np.unique(np.linspace(0, len(sampler) - 1, n).round().astype(np.intp))
    total, count = 0.0, 0
    with torch.no_grad():
        for b, start in enumerate(range(0, idx.size, batch_size)):
            chunk = idx[start : start + batch_size]
            g = torch.Generator(device=device).manual_seed(step_seed(seed, b, stream=1))
            loss = model.compute_loss(sampler.torch_batch(chunk, device), g)
            total += float(loss) * chunk.size
            count += chunk.size
    return total / count


def train(cfg: TrainConfig) -> TrainResult:
    """Train (or resume) a policy as ``cfg`` says; raises TrainError / DatasetError /
    CheckpointError (all ValueError) for bad inputs before anything is written."""
    demos, mcfg, device_kind = prepare(cfg)
    deterministic = torch.are_deterministic_algorithms_enabled()
    threads = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, demos, mcfg, device_kind)
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)


def _train(cfg: TrainConfig, demos: Demonstrations, mcfg: ModelConfig, device_kind: str) -> TrainResult:
    wall0 = time.perf_counter()
    spec = get_variant(cfg.variant)
    dist_info = _init_distributed(device_kind)
    device = f"cuda:{dist_info.local_rank}" if device_kind == "cuda" else "cpu"
    if device_kind == "cpu":
        torch.use_deterministic_algorithms(True)
    else:
        torch.cuda.set_device(dist_info.local_rank)
        torch.backends.cudnn.benchmark = False
    torch.manual_seed(cfg.seed)

    train_eps, val_eps = split_episodes(demos.n_episodes, cfg.val_ratio, cfg.seed)
    kwargs = {"horizon": mcfg.horizon, "n_obs_steps": mcfg.n_obs_steps, "vdf_horizon": mcfg.vdf_horizon}
    train_set = SequenceSampler(demos, train_eps, spec, cloud_channels=mcfg.cloud_channels, **kwargs)
    val_set = SequenceSampler(demos, val_eps, spec, cloud_channels=mcfg.cloud_channels, **kwargs)
    stats = fit_stats(demos, train_eps, spec, mcfg.cloud_channels)

    model = PolicyModel(spec, mcfg)
    model.normaliser.set_stats(stats)
    model.to(device)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, betas=(0.95, 0.999), eps=1e-8, weight_decay=cfg.weight_decay
    )
    ema = EMA(model, power=cfg.ema_power)
    start = 0
    if cfg.resume:
        start = load_train_state(cfg.stem, model, optimizer)
        from vista_rt.learning.checkpoint import load_checkpoint

        ema_model, _ = load_checkpoint(cfg.stem, device=device)
        ema.model.load_state_dict(ema_model.state_dict())
        ema.updates = start
    net: torch.nn.Module = model
    if dist_info.initialised:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[dist_info.local_rank] if device_kind == "cuda" else None)

    sampler: DistributedSampler[int] = DistributedSampler(
        train_set,  # type: ignore[arg-type]  # only len() is used
        num_replicas=dist_info.world,
        rank=dist_info.rank,
        shuffle=True,
        seed=cfg.seed,
        drop_last=True,
    )
    per_epoch_samples = len(sampler)
    if per_epoch_samples == 0:
        raise TrainError(f"no training samples ({len(train_set)} over {dist_info.world} ranks)")
    batch = min(cfg.batch_size, per_epoch_samples)
    batches_per_epoch = per_epoch_samples // batch

    meta = CheckpointMeta(
        variant=spec.name,
        task=cfg.task,
        model=mcfg,
        normaliser={k: v.to_json() for k, v in stats.items()},
        convert=demos.convert_options(),
        dataset={
            "path": str(Path(cfg.dataset).resolve()),
            "hash": demos.content_hash(),
            "episodes": demos.n_episodes,
            "available": demos.available,
            "train_episodes": train_eps,
            "val_episodes": val_eps,
        },
        train={
            **{
                k: (str(v) if isinstance(v, Path) else v)
                for k, v in asdict(cfg).items()
                if k not in ("progress", "stop_at", "threads")
            },
            "warmup_steps": cfg.warmup,
            "effective_batch": batch,
            "world_size": dist_info.world,
            "device": device_kind,
        },
        code=_code_version(),
    )
    if dist_info.main:
        log.info(
            "train.start",
            task=cfg.task,
            variant=spec.name,
            demos=demos.n_episodes,
            train_episodes=len(train_eps),
            val_episodes=len(val_eps),
            samples=len(train_set),
            params=sum(p.numel() for p in model.parameters()),
            steps=cfg.steps,
            start=start,
            device=device,
            world=dist_info.world,
        )
    bar = _progress(cfg, start) if dist_info.main else None
    history: list[dict[str, float]] = []
    running: list[float] = []
    train_loss = float("nan")
    val_loss: float | None = None
    order: list[int] = []
    epoch_loaded = -1
    try:
        stop = cfg.steps if cfg.stop_at is None else min(cfg.steps, cfg.stop_at)
        for step in range(start, stop):
            epoch, b = divmod(step, batches_per_epoch)
            if epoch != epoch_loaded:
                sampler.set_epoch(epoch)
                order = list(sampler)
                epoch_loaded = epoch
            idx = order[b * batch : (b + 1) * batch]
            lr = lr_at(step, cfg.lr, cfg.warmup, cfg.steps)
            for group in optimizer.param_groups:
                group["lr"] = lr
            g = torch.Generator(device=device).manual_seed(step_seed(cfg.seed, step, dist_info.rank))
            loss = net(train_set.torch_batch(idx, device), g)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            ema.update(model)
            running.append(float(loss.detach()))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{running[-1]:.4f}", lr=f"{lr:.1e}")
            done = step + 1
            if done % cfg.val_every == 0 or done == stop:
                train_loss = float(np.mean(running))
                running = []
                if dist_info.main:
                    val_loss = _validate(ema.model, val_set, batch, cfg.seed, device)
                    history.append({"step": done, "train_loss": train_loss, "val_loss": val_loss or float("nan")})
                    log.info("train.validation", step=done, train_loss=round(train_loss, 6),
                             val_loss=None if val_loss is None else round(val_loss, 6), lr=lr)  # fmt: skip
                    meta.metrics = {"step": done, "train_loss": train_loss, "val_loss": val_loss}
                    save_checkpoint(cfg.stem, ema.model, meta, raw_model=model, optimizer=optimizer, step=done)
                if dist_info.initialised:
                    import torch.distributed as dist

                    dist.barrier()
    finally:
        if bar is not None:
            bar.close()
        if dist_info.initialised:
            import torch.distributed as dist

            dist.destroy_process_group()
    _, meta_path, _ = checkpoint_files(cfg.stem)
    wall = time.perf_counter() - wall0
    return TrainResult(meta_path, stop, train_loss, val_loss, wall, start, history, dist_info.main)


def _progress(cfg: TrainConfig, start: int) -> Any:
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(
        total=cfg.steps, initial=start, desc=f"train {cfg.task}/{cfg.variant}", unit="step",
        file=sys.stderr, disable=None, dynamic_ncols=True,
    )  # fmt: skip


def _code_version() -> dict[str, Any]:
    import vista_rt
    from vista_rt.versions import git_commit

    return {"vista_rt": vista_rt.__version__, "git_commit": git_commit(), "torch": torch.__version__}
