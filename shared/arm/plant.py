"""The interface every arm implements: the twin here, the serial bridge on the real robot."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shared.arm.fk import FKBranch


@dataclass(frozen=True, slots=True)
class TipMeasurement:
    """One tip measurement.

    Attributes:
        tip_mm: (3,) x, y, z in mm in the arm frame (straight pose at (0, 0, -L)); None from an arm
            that measures no tip of its own (the serial bridge: on hardware the mocap measures it).
        fresh: False when the sample was lost and the previous one is repeated.
        fk_branch: which forward-kinematics solver produced it (twin only; None otherwise).
        motor_steps: (3,) the absolute motor positions the arm applied, steps, when they may differ
            from the command (the serial bridge: the integers the board echoed); None: the command.
    """

    tip_mm: np.ndarray | None
    fresh: bool
    fk_branch: FKBranch | None
    motor_steps: np.ndarray | None = None


class Plant(Protocol):
    """An arm the control loop can drive, one sample at a time."""

    def reset(self, seed: int | None = None) -> TipMeasurement:
        """Go to the start pose and return its measurement."""
        ...

    def step(self, steps: np.ndarray) -> TipMeasurement:
        """Apply the absolute motor command ``steps`` (3,) and return the next measurement."""
        ...

    def close(self) -> None:
        """Release the hardware."""
        ...
