"""Policy checkpoints: ``<name>.safetensors`` (the EMA weights, normaliser buffers included) +
``<name>.json`` (metadata), and for resuming ``<name>.train.safetensors`` (the raw weights and
the optimiser state; its safetensors metadata holds the step and the optimiser's settings).

The JSON is written last (after the weights, each through a temporary file and a rename), so a
checkpoint whose JSON exists is complete. Metadata::

    {format: "vista-rt/policy", version, variant, task, model: ModelConfig fields,
     normaliser: {field: {center, half, lo, hi}}, convert: the dataset's cloud options,
     dataset: {path, hash, episodes, available}, train: {seed, demos, steps, ...},
     code: {vista_rt, git_commit, torch}, metrics: {step, train_loss, val_loss}}

:func:`load_checkpoint` accepts the JSON, the weights file, their common stem, or a directory
holding exactly one checkpoint.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vista_rt.policy.variants import VARIANTS, VariantSpec

if TYPE_CHECKING:
    import torch

    from vista_rt.config import Config
    from vista_rt.policy.model import ModelConfig, PolicyModel

FORMAT = "vista-rt/policy"
VERSION = 1
TRAIN_STATE_FORMAT = "vista-rt/train-state"
WEIGHTS_SUFFIX = ".safetensors"
META_SUFFIX = ".json"
TRAIN_SUFFIX = ".train.safetensors"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (one line naming the file and the problem)."""


@dataclass
class CheckpointMeta:
    variant: str
    task: str
    model: ModelConfig
    normaliser: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    convert: dict[str, Any] = field(default_factory=dict)
    dataset: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    code: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None  # the JSON file it was read from

    @property
    def spec(self) -> VariantSpec:
        return VARIANTS[self.variant]

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "variant": self.variant,
            "task": self.task,
            "model": self.model.to_json(),
            "normaliser": self.normaliser,
            "convert": self.convert,
            "dataset": self.dataset,
            "train": self.train,
            "code": self.code,
            "metrics": self.metrics,
        }

    @staticmethod
    def from_json(d: Mapping[str, Any], source: Path) -> CheckpointMeta:
        from vista_rt.policy.model import ModelConfig

        if not isinstance(d, Mapping):
            raise CheckpointError(f"{source}: not a checkpoint (expected a JSON object)")
        if d.get("format") != FORMAT:
            raise CheckpointError(f"{source}: format {d.get('format')!r}, expected {FORMAT!r}")
        if d.get("version") != VERSION:
            raise CheckpointError(f"{source}: checkpoint version {d.get('version')!r}, this build reads {VERSION}")
        variant = d.get("variant")
        if variant not in VARIANTS:
            raise CheckpointError(f"{source}: unknown variant {variant!r}; known variants: {', '.join(VARIANTS)}")
        try:
            model = ModelConfig.from_json(d["model"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{source}: bad model config: {' '.join(str(exc).split())}") from exc
        return CheckpointMeta(
            variant=str(variant),
            task=str(d.get("task", "")),
            model=model,
            normaliser=dict(d.get("normaliser", {})),
            convert=dict(d.get("convert", {})),
            dataset=dict(d.get("dataset", {})),
            train=dict(d.get("train", {})),
            code=dict(d.get("code", {})),
            metrics=dict(d.get("metrics", {})),
            path=source,
        )

    def check_against(self, cfg: Config, variant: str | None = None) -> None:
        """Raise :class:`CheckpointError` where this checkpoint cannot run under ``cfg``: another
        variant, task or ``n_obs_steps``; for variants with a VDF branch another perception horizon
        or number of VDF points; ``n_action_steps`` beyond what the horizon holds."""
        where = self.path or "checkpoint"
        m = self.model
        problems = []
        if variant is not None and variant != self.variant:
            problems.append(f"variant {self.variant}, not {variant}")
        if cfg.task.name != self.task:
            problems.append(f"task {self.task}, the config runs {cfg.task.name}")
        if cfg.policy.n_obs_steps != m.n_obs_steps:
            problems.append(f"n_obs_steps {m.n_obs_steps}, the config has policy.n_obs_steps {cfg.policy.n_obs_steps}")
        if self.spec.deformation != "none":
            if cfg.perception.horizon != m.vdf_horizon:
                problems.append(
                    f"VDF window {m.vdf_horizon}, the config has perception.horizon {cfg.perception.horizon}"
                )
            if cfg.perception.n_points != m.vdf_points:
                problems.append(
                    f"{m.vdf_points} VDF points, the config has perception.n_points {cfg.perception.n_points}"
                )
        if m.n_obs_steps - 1 + cfg.policy.n_action_steps > m.horizon:
            problems.append(
                f"horizon {m.horizon} holds {m.horizon - m.n_obs_steps + 1} actions per chunk, "
                f"the config asks policy.n_action_steps {cfg.policy.n_action_steps}"
            )
        if problems:
            raise CheckpointError(f"{where}: " + "; ".join(problems))


def checkpoint_files(stem: Path) -> tuple[Path, Path, Path]:
    """(weights, metadata, training state) of the checkpoint ``stem`` (a path without suffix)."""
    return (
        stem.with_name(stem.name + WEIGHTS_SUFFIX),
        stem.with_name(stem.name + META_SUFFIX),
        stem.with_name(stem.name + TRAIN_SUFFIX),
    )


def resolve_checkpoint(path: Path | str) -> Path:
    """The stem of the checkpoint ``path`` names (see the module docstring)."""
    p = Path(path)
    if p.is_dir():
        metas = sorted(q for q in p.glob("*" + META_SUFFIX) if _is_policy_json(q))
        if len(metas) != 1:
            found = "none" if not metas else ", ".join(q.name for q in metas)
            raise CheckpointError(f"{p}: expected one checkpoint (<name>.json) in the directory, found {found}")
        return metas[0].with_name(metas[0].name[: -len(META_SUFFIX)])
    name = p.name
    for suffix in (TRAIN_SUFFIX, WEIGHTS_SUFFIX, META_SUFFIX):
        if name.endswith(suffix):
            return p.with_name(name[: -len(suffix)])
    return p


def _is_policy_json(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8") as f:
            return bool(json.load(f).get("format") == FORMAT)
    except (OSError, ValueError, AttributeError):
        return False


def read_meta(path: Path | str) -> CheckpointMeta:
    _, meta_path, _ = checkpoint_files(resolve_checkpoint(path))
    if not meta_path.is_file():
        raise CheckpointError(f"{meta_path}: checkpoint metadata not found")
    try:
        with open(meta_path, encoding="utf-8") as f:
            raw = json.load(f)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{meta_path}: unreadable checkpoint metadata ({' '.join(str(exc).split())})") from exc
    return CheckpointMeta.from_json(raw, meta_path)


def _read_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import safe_open

    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint weights not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            return {k: f.get_tensor(k) for k in f.keys()}, dict(meta)  # noqa: SIM118 (safe_open is no mapping)
    except Exception as exc:  # safetensors raises its own SafetensorError (and OSError)
        raise CheckpointError(f"{path}: corrupt weights file ({' '.join(str(exc).split())})") from exc


def _load_into(model: torch.nn.Module, tensors: Mapping[str, torch.Tensor], source: Path) -> None:
    expected = model.state_dict()
    missing = [k for k in expected if k not in tensors]
    unexpected = [k for k in tensors if k not in expected]
    wrong = [
        f"{k} {tuple(tensors[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if k in tensors and tuple(tensors[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or wrong:
        parts = []
        if wrong:
            parts.append(f"shape mismatch (file vs model) in {len(wrong)} tensors, e.g. {wrong[0]}")
        if missing:
            parts.append(f"{len(missing)} tensors missing, e.g. {missing[0]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensors, e.g. {unexpected[0]}")
        raise CheckpointError(f"{source}: weights do not fit the model its metadata describes: " + "; ".join(parts))
    model.load_state_dict(dict(tensors), strict=True)


def _write_atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o666 & ~umask)
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _cpu_tensors(state: Mapping[str, torch.Tensor], prefix: str = "") -> dict[str, torch.Tensor]:
    return {prefix + k: v.detach().to("cpu").contiguous().clone() for k, v in state.items()}


def save_checkpoint(
    stem: Path,
    model: PolicyModel,
    meta: CheckpointMeta,
    *,
    raw_model: torch.nn.Module | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    step: int | None = None,
) -> Path:
    """Write the checkpoint ``stem`` (``model`` holds the weights to ship: the EMA ones); with
    ``raw_model`` and ``optimizer`` also the training state for resuming. Returns the JSON path."""
    from safetensors.torch import save_file

    weights, meta_path, train_path = checkpoint_files(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    tag = {"format": FORMAT, "variant": meta.variant, "task": meta.task}
    _write_atomic(weights, lambda p: save_file(_cpu_tensors(model.state_dict()), str(p), metadata=tag))
    if raw_model is not None and optimizer is not None:
        tensors = _cpu_tensors(raw_model.state_dict(), "model.")
        opt = optimizer.state_dict()
        for pid, st in opt["state"].items():
            for key, value in st.items():
                import torch

                t = value if isinstance(value, torch.Tensor) else torch.tensor(value)
                tensors[f"optim.{pid}.{key}"] = t.detach().to("cpu").contiguous().clone()
        info = {
            "format": TRAIN_STATE_FORMAT,
            "variant": meta.variant,
            "task": meta.task,
            "step": str(step if step is not None else 0),
            "param_groups": json.dumps(opt["param_groups"]),
        }
        _write_atomic(train_path, lambda p: save_file(tensors, str(p), metadata=info))
    text = json.dumps(meta.to_json(), indent=2, sort_keys=False) + "\n"
    _write_atomic(meta_path, lambda p: p.write_text(text, encoding="utf-8"))
    return meta_path


def load_checkpoint(path: Path | str, device: torch.device | str = "cpu") -> tuple[PolicyModel, CheckpointMeta]:
    """The policy (eval mode, EMA weights, on ``device``) and its metadata; raises
    :class:`CheckpointError` for a missing or corrupt file, another format or version, an
    unknown variant, or weights whose shapes do not match the model config."""
    from vista_rt.policy.model import PolicyModel

    stem = resolve_checkpoint(path)
    meta = read_meta(stem)
    weights, _, _ = checkpoint_files(stem)
    tensors, info = _read_tensors(weights)
    if info.get("format", FORMAT) != FORMAT or info.get("variant", meta.variant) != meta.variant:
        raise CheckpointError(
            f"{weights}: weights of variant {info.get('variant')!r}, the metadata says {meta.variant!r}"
        )
    try:
        model = PolicyModel(meta.spec, meta.model)
    except ValueError as exc:
        raise CheckpointError(f"{meta.path}: {' '.join(str(exc).split())}") from exc
    _load_into(model, tensors, weights)
    return model.to(device).eval(), meta


def train_state_step(stem: Path) -> int:
    """The step ``<stem>.train.safetensors`` was written at (its header only is read)."""
    from safetensors import safe_open

    _, _, train_path = checkpoint_files(stem)
    try:
        with safe_open(str(train_path), framework="pt") as f:
            info = f.metadata() or {}
        if info.get("format") != TRAIN_STATE_FORMAT:
            raise CheckpointError(f"{train_path}: not a training state ({info.get('format')!r})")
        return int(info["step"])
    except CheckpointError:
        raise
    except Exception as exc:  # SafetensorError, OSError, KeyError, ValueError
        raise CheckpointError(f"{train_path}: unreadable training state ({' '.join(str(exc).split())})") from exc


def load_train_state(stem: Path, raw_model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> int:
    """Restore the raw weights and the optimiser from ``<stem>.train.safetensors``; returns the step."""
    _, _, train_path = checkpoint_files(stem)
    tensors, info = _read_tensors(train_path)
    if info.get("format") != TRAIN_STATE_FORMAT:
        raise CheckpointError(f"{train_path}: not a training state ({info.get('format')!r})")
    _load_into(raw_model, {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, train_path)
    state: dict[int, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, key = k.split(".", 2)
            state.setdefault(int(pid), {})[key] = v
    try:
        groups = json.loads(info["param_groups"])
        step = int(info["step"])
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"{train_path}: bad optimiser state ({' '.join(str(exc).split())})") from exc
    return step
