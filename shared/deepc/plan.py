"""What a DeePC solve returns, and the interface every solver backend implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Plan:
    """Optimal input and output sequences of one solve of eq. (7).

    Attributes:
        u_steps: (N, m) planned inputs u_t .. u_{t+N-1} in steps (unrounded).
        y_mm: (N, p) predicted outputs in mm.
        active_bounds: input/output bounds active at the optimum, a diagnostic whose count is the
            backend's: the fast solver counts the bounds with a nonzero multiplier, Clarabel the
            bounds met within ``ACTIVE_TOL`` = 1e-5 (scaled units: an interior-point solution
            stops about 1e-6 inside a bound it holds), so a bound that holds with a zero multiplier,
            or is within 1e-5 of holding, counts for Clarabel only.
        backend: name of the solver that produced it.
        iterations: active-set or interior-point iterations (0 for the explicit map).
        g: (r,) optimal reduced decision vector, when the caller asked for it.
    """

    u_steps: np.ndarray
    y_mm: np.ndarray
    active_bounds: int
    backend: str
    iterations: int
    g: np.ndarray | None = None


class Solver(Protocol):
    """A backend that solves eq. (7) exactly for one instance."""

    name: str

    def solve(self, u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray, *, want_g: bool = False) -> Plan:
        """Plan from past inputs (T_ini, m) steps, past outputs (T_ini, p) mm and reference (N, p) mm.

        Raises:
            InputError: wrong shape or non-finite data (names the argument).
            SolverError: the problem could not be solved.
        """
        ...
