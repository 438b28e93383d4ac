"""References for training and checkpoint selection, all (steps, 3) tip positions in mm.

The test reference of Table I is the paper's circle. Training may use it (as the paper does) or
random curricula of circles and multi-step holds. Checkpoint selection uses
:func:`validation_references`, which are neither the test circle nor the unseen multi-step.
"""

from __future__ import annotations

import math

import numpy as np

from shared.arm.params import ArmParams
from shared.references import circle, multistep, tips_from_poses
from shared.rl.config import CurriculumConfig, ReferenceConfig

# Validation: two circles that differ from the test circle in bending angle, period, sense and
# phase (the test metric is steady-state tracking of a circle), with noise seeds apart from the
# test seeds. (theta deg, period samples, sense, phase deg)
VALIDATION_CIRCLES = {"circle_35deg_reversed": (35.0, 120, -1.0, 90.0), "circle_50deg": (50.0, 160, 1.0, 200.0)}
VALIDATION_SEED_BASE = 10_000
# Normalisation's calibration circle: neither the test circle nor a validation one, with the test
# circle's period, so that the 144-step window spans one period (theta deg, period, sense, phase deg).
CALIBRATION_CIRCLE = (40.0, 144, -1.0, 45.0)


def random_circle(rng: np.random.Generator, config: CurriculumConfig, params: ArmParams, steps: int) -> np.ndarray:
    """A circle of random bending angle, period, sense and phase."""
    theta = math.radians(rng.uniform(*config.theta_deg))
    period = int(rng.integers(config.period_steps[0], config.period_steps[1] + 1))
    sense = 1.0 if rng.random() < 0.5 else -1.0
    phase = rng.uniform(0.0, 2.0 * math.pi)
    direction = phase + sense * 2.0 * math.pi * np.arange(steps) / period
    return tips_from_poses(np.full(steps, theta), direction, params)


def random_holds(rng: np.random.Generator, config: CurriculumConfig, params: ArmParams, steps: int) -> np.ndarray:
    """Piecewise-constant poses held for random lengths (a random multi-step reference)."""
    theta = np.empty(steps)
    direction = np.empty(steps)
    start = 0
    while start < steps:
        length = int(rng.integers(config.hold_steps[0], config.hold_steps[1] + 1))
        theta[start:start + length] = math.radians(rng.uniform(*config.theta_deg))
        direction[start:start + length] = rng.uniform(0.0, 2.0 * math.pi)
        start += length
    return tips_from_poses(theta, direction, params)


def sample_reference(rng: np.random.Generator, config: ReferenceConfig, params: ArmParams, steps: int) -> np.ndarray:
    """The reference of one episode; draws from ``rng`` only for the curriculum."""
    if config.kind == "circle":
        return circle(params, steps)
    if config.kind == "multistep":
        return multistep(params, steps)
    if rng.random() < config.curriculum.circle_fraction:
        return random_circle(rng, config.curriculum, params, steps)
    return random_holds(rng, config.curriculum, params, steps)


def _circle(params: ArmParams, steps: int, theta_deg: float, period: int, sense: float,
            phase_deg: float) -> np.ndarray:
    direction = math.radians(phase_deg) + sense * 2.0 * math.pi * np.arange(steps) / period
    return tips_from_poses(np.full(steps, math.radians(theta_deg)), direction, params)


def calibration_reference(params: ArmParams, steps: int) -> np.ndarray:
    """(steps, 3) mm: the circle normalisation calibrates on (never the test circle)."""
    return _circle(params, steps, *CALIBRATION_CIRCLE)


def validation_references(params: ArmParams, steps: int) -> dict[str, np.ndarray]:
    """Named validation references for checkpoint selection (never the test circle)."""
    return {name: _circle(params, steps, *circle) for name, circle in VALIDATION_CIRCLES.items()}
