"""The learning-rate schedule: `constant` (the paper's) or `cosine` decay, each after a linear warm-up.

The rate is a pure function of the optimiser step, so a resumed run sets the same rates as an
uninterrupted one.
"""

from __future__ import annotations

import math

SCHEDULES = ("constant", "cosine")


def learning_rate(base: float, schedule: str, step: int, total_steps: int, warmup_steps: int) -> float:
    """The rate of optimiser step `step` (0-based) of `total_steps`, after `warmup_steps` of warm-up."""
    if step < warmup_steps:
        return base * (step + 1) / warmup_steps
    if schedule == "constant":
        return base
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return base * 0.5 * (1.0 + math.cos(math.pi * progress))
