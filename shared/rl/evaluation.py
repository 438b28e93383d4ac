"""Evaluation of trigger policies on the twin (the metrics of :mod:`shared.metrics`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from shared.controller import Controller
from shared.episode import twin_episode
from shared.metrics import REWARD_WEIGHT
from shared.rl.normalisation import Scales
from shared.trigger.loop import SolveFn
from shared.trigger.policies import TriggerPolicy


def evaluate(controller: Controller, policy: TriggerPolicy, references: Mapping[str, np.ndarray],
             seeds: Sequence[int], rho: float, solve: SolveFn | None = None,
             weight: float = REWARD_WEIGHT) -> dict[str, list[dict]]:
    """Metrics of every (reference, seed) episode, by reference name; returns with W = ``weight`` I."""
    return {name: [twin_episode(controller, policy, ref, seed, rho, solve, weight=weight).metrics() for seed in seeds]
            for name, ref in references.items()}


def score(metrics: dict, rho: float, scales: Scales | None = None) -> float:
    """The training objective of one episode: its return, in scaled units when normalisation is on.

    ``metrics["return"]`` = -(sum ||e||^2_W + rho * solves); with scales the tracking part is
    divided by the calibrated stage cost, as in the normalised reward.
    """
    if scales is None:
        return float(metrics["return"])
    tracking = -(metrics["return"] + rho * metrics["solves"])
    return -(tracking / scales.stage_cost + rho * metrics["solves"])


def mean_metrics(runs: Sequence[dict]) -> dict[str, float]:
    """Mean of every numeric metric over episodes."""
    keys = [k for k, v in runs[0].items() if isinstance(v, (int, float))]
    return {k: float(np.mean([r[k] for r in runs])) for k in keys}
