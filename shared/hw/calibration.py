"""The mocap's calibration offset, from frames of the straight arm.

With the arm straight its tip is at (0, 0, -L) in the arm frame (``ArmParams().module.length_mm``).
The NatNet tips mapped to the arm's axes but without an offset average to some other point; the
offset that the mocap adds after the mapping (``--offset-mm``) is the difference. A spread of the
frames well beyond the mocap's noise means the arm or the body moved while they were taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import EtdeepcError
from shared.validate import finite_array

MIN_FRAMES = 10  # fewer frames give no spread worth the name
MAX_SPREAD_MM = 0.5  # per-axis standard deviation beyond which the arm is taken to have moved, mm (the noise: ~0.02)


class CalibrationError(EtdeepcError):
    """The frames cannot calibrate the mocap: too few, or the tip moved while they were taken."""


@dataclass(frozen=True)
class Calibration:
    """The offset that puts the straight tip where the arm frame has it, and the frames behind it.

    Attributes:
        offset_mm: (3,) offset to add after the axis mapping (``--offset-mm``), mm.
        mean_mm: (3,) mean of the mapped tips without an offset, mm.
        spread_mm: (3,) per-axis standard deviation of those tips, mm.
        frames: frames averaged.
    """

    offset_mm: np.ndarray
    mean_mm: np.ndarray
    spread_mm: np.ndarray
    frames: int

    def option(self) -> str:
        """The mocap option that applies the offset, e.g. ``--offset-mm=-1.2345,0.0321,-183.0010`` (with
        ``=``: a value starting with a minus sign would be read as an option of its own)."""
        return "--offset-mm=" + ",".join(f"{value:.4f}" for value in self.offset_mm)


def calibrate(tips_mm: np.ndarray, straight_mm: np.ndarray, max_spread_mm: float = MAX_SPREAD_MM) -> Calibration:
    """The offset (mm) that moves the mean of ``tips_mm`` onto ``straight_mm``.

    Args:
        tips_mm: (n, 3) tips of the straight arm, mapped to the arm's axes, without an offset, mm.
        straight_mm: (3,) the straight tip in the arm frame, (0, 0, -L), mm.
        max_spread_mm: largest per-axis standard deviation of the tips taken for a still arm, mm.

    Raises:
        InputError: ``tips_mm`` or ``straight_mm`` of the wrong shape or not finite.
        CalibrationError: fewer than :data:`MIN_FRAMES` tips, or a spread beyond ``max_spread_mm``.
    """
    tips = finite_array(tips_mm, "tips_mm", shape=(None, 3))
    straight = finite_array(straight_mm, "straight_mm", shape=(3,))
    if len(tips) < MIN_FRAMES:
        raise CalibrationError(f"{len(tips)} frames of the tip; at least {MIN_FRAMES} are needed")
    mean, spread = tips.mean(axis=0), tips.std(axis=0)
    if np.any(spread > max_spread_mm):
        raise CalibrationError(
            f"the tip moved while it was measured: spread {_mm(spread)} mm over {len(tips)} frames, more than "
            f"{max_spread_mm:g} mm (hold the arm still and straight, and check that the body tracks steadily)")
    return Calibration(offset_mm=straight - mean, mean_mm=mean, spread_mm=spread, frames=len(tips))


def _mm(values: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in values) + ")"
