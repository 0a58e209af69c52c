"""Exponential moving average of a model's weights (Diffusion Policy's ``EMAModel`` schedule):
``decay = 1 - (1 + s) ** -power`` clamped to [0, max_decay], with ``s = updates - 1`` (the
first update copies the weights); buffers (the normaliser) are copied."""

from __future__ import annotations

import copy
from typing import Generic, TypeVar

import torch
from torch import nn

M = TypeVar("M", bound=nn.Module)


def ema_decay(updates: int, power: float = 0.75, max_decay: float = 0.9999) -> float:
    """The decay applied at the ``updates``-th update (0-based)."""
    step = updates - 1
    if step <= 0:
        return 0.0
    return float(min(max(1.0 - (1.0 + step) ** -power, 0.0), max_decay))


class EMA(Generic[M]):
    def __init__(self, model: M, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power = power
        self.max_decay = max_decay
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        decay = ema_decay(self.updates, self.power, self.max_decay)
        for ema_p, p in zip(self.model.parameters(), model.parameters(), strict=True):
            ema_p.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
        for ema_b, b in zip(self.model.buffers(), model.buffers(), strict=True):
            ema_b.copy_(b)
        self.updates += 1
