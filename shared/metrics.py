"""Episode metrics (as the reference implementation's test scripts compute them) and the reward of
the trigger MDP (paper §III-C)."""

from __future__ import annotations

import numpy as np

from shared.errors import InputError
from shared.references import CIRCLE_PERIOD

RMSE_WINDOW = CIRCLE_PERIOD  # samples: one period of the circle, which excludes the start transient
REWARD_WEIGHT = 3.33  # W = 3.33 I


def stage_reward(error_mm: np.ndarray, solved: bool, rho: float, weight: float = REWARD_WEIGHT,
                 cost_scale: float = 1.0) -> float:
    """R_t = -(||e_t||_W^2 / cost_scale + rho delta_t) with W = weight * I and delta_t the action after
    the override; ``cost_scale`` is the normalised reward's scale of the tracking cost (1: the paper's reward)."""
    return -(weight * float(error_mm @ error_mm) / cost_scale + rho * float(solved))


def rmse_mm(y_mm: np.ndarray, r_mm: np.ndarray, window: int | None = RMSE_WINDOW) -> float:
    """sqrt(mean ||y_t - r_t||^2) over the last ``window`` steps (all steps when None, or when there are fewer).

    See :func:`rmse_window` for the span actually used.
    """
    err = (np.asarray(y_mm) - np.asarray(r_mm))[len(y_mm) - rmse_window(len(y_mm), window):]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def rmse_window(steps: int, window: int | None = RMSE_WINDOW) -> int:
    """Number of steps :func:`rmse_mm` averages over in an episode of ``steps`` steps."""
    if window is not None and window < 1:
        raise InputError("window", f"must be at least 1 step (None: all steps), got {window}")
    return steps if window is None else min(window, steps)
