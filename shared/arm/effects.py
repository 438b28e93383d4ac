"""Opt-in non-ideal effects of the real arm, all off by default so the paper's numbers reproduce.

They are the domain randomisation of the RL trigger and the stand-in "hardware" of sim-to-real
studies. Each is a small state machine applied once per sample, in this order:
command -> stepper lag and slew limit -> tendon backlash -> statics -> payload offset -> noise
-> measurement latency -> dropout.
"""

from __future__ import annotations

import collections
import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class NonIdealEffects(BaseModel):
    """Parameters of the non-ideal effects; the defaults switch every one of them off."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    sample_period_s: float = Field(0.25, gt=0, description="control period (4 Hz in the paper)")
    lag_time_constant_s: float = Field(0.0, ge=0, description="first-order stepper lag; 0 = none")
    max_rate_steps_per_s: float = Field(0.0, ge=0, description="stepper slew limit; 0 = unlimited")
    backlash_steps: float = Field(0.0, ge=0, description="width of the tendon play (dead band)")
    latency_samples: int = Field(0, ge=0, le=20, description="measurement delay in samples")
    dropout_prob: float = Field(0.0, ge=0, lt=1, description="chance a measurement is lost (held)")
    payload_offset_mm: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="constant tip displacement under a payload"
    )

    @property
    def active(self) -> bool:
        """True when any effect is switched on."""
        return self != NonIdealEffects(sample_period_s=self.sample_period_s)


class ActuatorDynamics:
    """Motor lag, slew limit and backlash: commanded steps -> effective tendon steps (floats)."""

    def __init__(self, effects: NonIdealEffects) -> None:
        self.effects = effects
        tau = effects.lag_time_constant_s
        self._lag_gain = 1.0 if tau == 0.0 else 1.0 - math.exp(-effects.sample_period_s / tau)
        rate = effects.max_rate_steps_per_s
        self._max_step = math.inf if rate == 0.0 else rate * effects.sample_period_s
        self.reset(np.zeros(3))

    def reset(self, steps: np.ndarray) -> None:
        """Start at rest at ``steps`` with the play centred."""
        self.motor = np.asarray(steps, dtype=float).copy()
        self.tendon = self.motor.copy()

    def apply(self, command: np.ndarray) -> np.ndarray:
        """Advance one sample towards ``command``; returns the effective tendon position (3,)."""
        move = self._lag_gain * (command - self.motor)
        self.motor = self.motor + np.clip(move, -self._max_step, self._max_step)
        half = 0.5 * self.effects.backlash_steps
        # Backlash operator: the tendon moves only when the motor pushes past the play.
        self.tendon = np.clip(self.tendon, self.motor - half, self.motor + half)
        return self.tendon


class MeasurementChannel:
    """Latency and dropout between the true tip and what the controller receives."""

    def __init__(self, effects: NonIdealEffects, rng: np.random.Generator) -> None:
        self.effects = effects
        self.rng = rng
        self.reset(np.zeros(3))

    def reset(self, tip_mm: np.ndarray) -> None:
        """Fill the delay line with ``tip_mm``."""
        self._queue: collections.deque[np.ndarray] = collections.deque(
            [tip_mm.copy()] * (self.effects.latency_samples + 1), maxlen=self.effects.latency_samples + 1
        )
        self.last_delivered = tip_mm.copy()

    def deliver(self, tip_mm: np.ndarray) -> tuple[np.ndarray, bool]:
        """Push this sample's measurement; returns (delivered tip, fresh) where fresh=False is a held one."""
        self._queue.append(tip_mm)
        delayed = self._queue[0]
        if self.effects.dropout_prob > 0.0 and self.rng.random() < self.effects.dropout_prob:
            return self.last_delivered.copy(), False
        self.last_delivered = delayed.copy()
        return delayed.copy(), True
