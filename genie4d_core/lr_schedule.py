"""Learning-rate schedules shared by the training loops (pure functions of the step, so resume needs no state)."""
from __future__ import annotations

import math

from genie4d_core.errors import ConfigError

SCHEDULES = ("constant", "cosine")


def warmup_cosine(step: int, steps: int, peak: float, final_scale: float, warmup: int = 0) -> float:
    """Learning rate at optimiser step ``step`` (1-based) of ``steps``: linear warm-up to ``peak`` over ``warmup``
    steps, then cosine decay to ``final_scale * peak`` at the last step."""
    if step <= warmup:
        return peak * step / max(warmup, 1)
    p = (step - warmup) / max(steps - warmup, 1)
    return peak * (final_scale + (1.0 - final_scale) * 0.5 * (1.0 + math.cos(math.pi * min(p, 1.0))))


def scheduled_lr(schedule: str, step: int, steps: int, peak: float, final_scale: float, warmup: int = 0) -> float:
    """``constant`` (``peak`` at every step) or ``cosine`` (:func:`warmup_cosine`); ConfigError for anything else."""
    if schedule == "constant":
        return peak
    if schedule == "cosine":
        return warmup_cosine(step, steps, peak, final_scale, warmup)
    raise ConfigError(f"unknown learning-rate schedule {schedule!r}; expected one of {', '.join(SCHEDULES)}")
