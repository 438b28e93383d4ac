"""Threshold tuning: the static rule whose trigger rate matches a target (the paper's equal-budget baseline)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from shared.episode import twin_episode
from shared.errors import InputError
from shared.progress import progress
from shared.trigger.policies import ThresholdPolicy

if TYPE_CHECKING:
    from shared.controller import Controller


def mean_rate(controller: Controller, threshold: float, reference: np.ndarray, seeds: list[int]) -> tuple[float, float]:
    """Mean trigger rate (fraction of steps) and RMSE (mm) of the rule with ``threshold`` (mm) over ``seeds``."""
    runs = [twin_episode(controller, ThresholdPolicy(threshold), reference, s, 0.0).metrics() for s in seeds]
    return float(np.mean([r["trigger_rate"] for r in runs])), float(np.mean([r["rmse_mm"] for r in runs]))


def check_target_rate(target: float) -> float:
    """A trigger rate to tune for: in (0, 1]; raises :class:`InputError` otherwise."""
    if not 0.0 < target <= 1.0:
        raise InputError("target_rate", f"must lie in (0, 1], got {target}")
    return target


def tune_threshold(controller: Controller, target: float, reference: np.ndarray, seeds: list[int],
                   high_mm: float = 10.0, iterations: int = 40) -> dict[str, float]:
    """Bisection on the threshold (mm) for a mean trigger rate closest to ``target`` (rate falls with it)."""
    check_target_rate(target)
    lo, hi = 0.0, high_mm
    rate_lo, rmse_lo = mean_rate(controller, lo, reference, seeds)
    rate_hi, rmse_hi = mean_rate(controller, hi, reference, seeds)
    best = min(((abs(rate_lo - target), lo, rate_lo, rmse_lo), (abs(rate_hi - target), hi, rate_hi, rmse_hi)))
    for _ in progress(range(iterations), desc="bisection", unit="step"):
        mid = 0.5 * (lo + hi)
        rate, rmse = mean_rate(controller, mid, reference, seeds)
        best = min(best, (abs(rate - target), mid, rate, rmse))
        if rate > target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-5:
            break
    _, threshold, rate, rmse = best
    return {"threshold_mm": threshold, "trigger_rate": rate, "rmse_mm": rmse, "target_rate": target}
