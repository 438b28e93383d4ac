"""Trigger policies: they propose a_t from the observation s_t = [e_t, de_t] (paper §III-C)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from shared.errors import InputError


class TriggerPolicy(Protocol):
    """Proposes whether to re-solve; the supervisor may still force a solve."""

    name: str

    def reset(self, seed: int | None) -> None:
        """Start an episode; a stochastic policy reseeds its sampler here."""
        ...

    def propose(self, observation: np.ndarray) -> bool:
        """a_t for the observation (6,) = [e (mm), de (mm)], e = r - y of the last sample."""
        ...


class _Deterministic:
    """Policies without internal randomness have nothing to reset."""

    def reset(self, seed: int | None) -> None:
        """Nothing to do."""


class PeriodicPolicy(_Deterministic):
    """Classic receding-horizon DeePC: solve at every step."""

    name = "periodic"

    def propose(self, observation: np.ndarray) -> bool:
        """Always True."""
        return True


class ThresholdPolicy(_Deterministic):
    """Static rule of the reference: solve when ||r_{t-1} - y_{t-1}|| exceeds a threshold (mm)."""

    def __init__(self, threshold_mm: float) -> None:
        if isinstance(threshold_mm, bool) or not isinstance(threshold_mm, int | float | np.floating | np.integer) \
                or not np.isfinite(threshold_mm) or threshold_mm < 0:
            raise InputError("threshold_mm", f"must be a finite number >= 0, got {threshold_mm!r}")
        self.threshold_mm = float(threshold_mm)
        self.name = f"threshold:{self.threshold_mm:g}"

    def propose(self, observation: np.ndarray) -> bool:
        """True when the 3-D error norm is above the threshold."""
        return bool(np.linalg.norm(observation[:3]) > self.threshold_mm)


class LearnedPolicy:
    """A trained trigger: any callable observation (6,) -> action in {0, 1}.

    Args:
        act: the network's action for an observation.
        name: label in results.
        reseed: called with the episode seed at every reset, for policies that sample actions.
    """

    def __init__(self, act: Callable[[np.ndarray], int], name: str = "learned",
                 reseed: Callable[[int | None], None] | None = None) -> None:
        self._act = act
        self._reseed = reseed
        self.name = name

    def reset(self, seed: int | None) -> None:
        """Reseed the action sampler (if any) for a reproducible episode."""
        if self._reseed is not None:
            self._reseed(seed)

    def propose(self, observation: np.ndarray) -> bool:
        """The network's action."""
        return bool(self._act(observation))
