"""The reference learning-rate schedule and the iteration warm-up (DESIGN.md §5)."""

from __future__ import annotations

import math


def lr_factor(step: int, total: int, warmup_iters: int = 1000, warmup_factor: float = 0.001,
              anneal_point: float = 0.72) -> float:  # fmt: skip
    """Multiplier of the base learning rate at ``step`` of ``total``.

    Linear warm-up from ``warmup_factor`` over ``warmup_iters`` steps, flat until
    ``anneal_point`` of training, then cosine to 0.
    """
    if total <= 0:
        raise ValueError(f"total steps must be positive, got {total}")
    factor = 1.0
    if step < warmup_iters:
        alpha = step / warmup_iters
        factor = warmup_factor * (1 - alpha) + alpha
    start = anneal_point * total
    if step >= start:
        progress = min(1.0, (step - start) / max(1.0, total - start))
        factor *= 0.5 * (1 + math.cos(math.pi * progress))
    return factor


def train_iterations(epoch: float, iters: int = 4, warmup_epochs: float = 4) -> int:
    """Refinement iterations per sample at (0-based, fractional) ``epoch``.

    As the reference: with the 1-based epoch number ``k``, ``max(1, int(iters * k / warmup))``
    capped at ``iters``, i.e. 1, 2, 3, 4 iterations in epochs 1-4 for the paper's setting.
    """
    if warmup_epochs <= 0:
        return iters
    k = math.floor(max(0.0, epoch)) + 1
    return min(iters, max(1, int(iters * k / warmup_epochs)))
