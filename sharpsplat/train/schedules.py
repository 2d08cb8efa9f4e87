"""Learning-rate and SH-degree schedules (pure functions of the iteration: resume-safe)."""

from __future__ import annotations

import math


def exponential_lr(step: int, lr_init: float, lr_final: float, max_steps: int) -> float:
    """Log-linear interpolation from ``lr_init`` (step 0) to ``lr_final`` (step max_steps).

    Inria's ``get_expon_lr_func`` without the delay; equals gsplat's ExponentialLR with
    gamma = (lr_final / lr_init) ** (1 / max_steps).
    """
    t = min(max(step / max(max_steps, 1), 0.0), 1.0)
    return math.exp(math.log(lr_init) * (1.0 - t) + math.log(lr_final) * t)


def active_sh_degree(step: int, max_degree: int, every: int) -> int:
    """SH degree used at iteration ``step`` (1-based): one more every ``every`` iterations."""
    if every <= 0:
        return max_degree
    return min(max_degree, step // every)
