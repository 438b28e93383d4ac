"""Domain randomisation: draw the twin's non-ideal effects for one episode."""

from __future__ import annotations

import math

import numpy as np

from shared.arm.effects import NonIdealEffects
from shared.rl.config import RandomisationConfig


def sample_effects(rng: np.random.Generator, config: RandomisationConfig) -> NonIdealEffects:
    """Effects of one episode; all off when randomisation is disabled (draws nothing then)."""
    if not config.enabled:
        return NonIdealEffects()
    on = rng.random(6) < config.effect_probability
    lag = rng.uniform(*config.lag_time_constant_s)
    rate = rng.uniform(*config.max_rate_steps_per_s)
    backlash = rng.uniform(*config.backlash_steps)
    latency = int(rng.integers(config.latency_samples[0], config.latency_samples[1] + 1))
    dropout = rng.uniform(*config.dropout_prob)
    offset = rng.uniform(*config.payload_offset_mm)
    angle = rng.uniform(0.0, 2.0 * math.pi)
    return NonIdealEffects(
        lag_time_constant_s=lag if on[0] else 0.0,
        max_rate_steps_per_s=rate if on[1] else 0.0,
        backlash_steps=backlash if on[2] else 0.0,
        latency_samples=latency if on[3] else 0,
        dropout_prob=dropout if on[4] else 0.0,
        payload_offset_mm=(offset * math.cos(angle), offset * math.sin(angle), 0.0) if on[5] else (0.0, 0.0, 0.0),
    )
