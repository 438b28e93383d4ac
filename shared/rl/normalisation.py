"""Observation and reward scaling calibrated by periodic DeePC (see NormalisationConfig)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.controller import Controller
from shared.episode import run_episode
from shared.metrics import RMSE_WINDOW
from shared.references import EPISODE_STEPS
from shared.rl.curriculum import calibration_reference
from shared.trigger.policies import PeriodicPolicy

CALIBRATION_SEED = 20_000  # noise seed of calibration episodes, apart from test and validation seeds


@dataclass(frozen=True)
class Scales:
    """What periodic DeePC achieves in one domain.

    Attributes:
        error_mm: RMS of one error component e (mm) over the last 144 steps.
        delta_mm: RMS of one component of de (mm) over the same window.
        stage_cost: mean ||e||^2_W per step over the same window (reward units).
    """

    error_mm: float
    delta_mm: float
    stage_cost: float

    def observation(self, raw: np.ndarray, clip: float) -> np.ndarray:
        """Scaled observation clip([e / sigma_e, de / sigma_de]) of a raw (6,) one."""
        scale = np.repeat((self.error_mm, self.delta_mm), 3)
        return np.clip(raw / scale, -clip, clip)

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form (stored in policy files)."""
        return asdict(self)


def calibrate(controller: Controller, weight: float, effects: NonIdealEffects | None = None,
              params: ArmParams | None = None, seed: int = CALIBRATION_SEED) -> Scales:
    """Run periodic DeePC on the calibration circle in the domain ``effects`` and measure its scales.

    The calibration circle (:data:`shared.rl.curriculum.CALIBRATION_CIRCLE`) is not the test
    circle, so nothing the scales shape (observation, reward, validation score) has seen it.
    """
    params = params or ArmParams()
    reference = calibration_reference(params, EPISODE_STEPS)
    log = run_episode(SimArm(params, effects, seed=seed), controller.loop(), PeriodicPolicy(), reference,
                      rho=0.0, seed=seed)
    error = reference - np.asarray(log.y_mm)
    delta = np.diff(error, axis=0)
    window = slice(-RMSE_WINDOW, None)
    e, de = error[window], delta[window]
    floor = 1e-6  # a noise-free twin could otherwise give a zero scale
    return Scales(error_mm=max(float(np.sqrt(np.mean(e**2))), floor),
                  delta_mm=max(float(np.sqrt(np.mean(de**2))), floor),
                  stage_cost=max(float(weight * np.mean(np.sum(e**2, axis=1))), floor))
