"""Safe loading of the segmentation network's weights (safetensors: tensors only, no code).

The file carries a ``sha256`` of its tensors (names, dtypes, shapes and bytes in name order)
in its metadata. Loading refuses, with one :class:`WeightsError` line, a file that is
missing, not a safetensors file (truncated, corrupt), whose digest does not match its
tensors (edited), or whose tensor names/shapes do not match the network.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
from torch import nn

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "segnet.safetensors"


class WeightsError(ValueError):
    """The weights file cannot be used (one line: which file, what is wrong, what is expected)."""


def tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if t.numel():  # flatten first: 0-d tensors (BatchNorm counters) cannot be viewed as bytes
            h.update(t.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_weights(model: nn.Module, path: Path, metadata: dict[str, str] | None = None) -> str:
    """Write ``model``'s state dict with its digest; returns the digest."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    digest = tensor_digest(tensors)
    meta = dict(metadata or {})
    meta["sha256"] = digest
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)
    return digest


def load_weights(model: nn.Module, path: Path) -> dict[str, str]:
    """Load ``path`` into ``model`` (strict); returns the file's metadata."""
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise WeightsError(f"segmentation weights {path}: file not found (expected a .safetensors file)")
    try:
        tensors: dict[str, torch.Tensor] = {}
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            for k in f.keys():  # noqa: SIM118 (safe_open has keys(), no iteration)
                tensors[k] = f.get_tensor(k)
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise WeightsError(f"segmentation weights {path}: not a readable safetensors file ({exc})") from None
    expected = meta.get("sha256")
    if not expected:
        raise WeightsError(f"segmentation weights {path}: no sha256 in the metadata (write it with save_weights)")
    if tensor_digest(tensors) != expected:
        raise WeightsError(f"segmentation weights {path}: tensor digest does not match the file's sha256 (modified?)")
    want = model.state_dict()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise WeightsError(
            f"segmentation weights {path}: tensors do not match the network "
            f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, unexpected {extra[:3]})"
        )
    for k, t in tensors.items():
        if tuple(t.shape) != tuple(want[k].shape):
            raise WeightsError(
                f"segmentation weights {path}: {k} has shape {tuple(t.shape)}, "
                f"the network expects {tuple(want[k].shape)}"
            )
    model.load_state_dict(tensors, strict=True)
    return meta
