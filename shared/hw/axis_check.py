"""Does the mocap see the arm move as the arm frame has it? Pull each tendon alone and compare.

Pulling tendon i alone by p steps bends the arm towards it: the twin predicts the tip's
displacement (sideways along the tendon's direction, 0, 120 or 240 deg, and a small rise). The
measured displacements are compared with those predictions:

* matched by a signed permutation of the axes other than the identity: the mocap's axis mapping
  (``--natnet-axes``) is off by it, and the mapping that corrects it is named;
* matched by none (an angle beyond :data:`MAX_ANGLE_DEG` whatever the permutation): the tendons'
  wiring or order differs from the twin's, or the arm is mounted turned against the mocap's axes;
* their lengths against the prediction's (``scales``) test what a motor step is on the arm
  (the firmware's steps per revolution against the twin's).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.arm.params import ArmParams
from shared.arm.plant import Plant
from shared.arm.twin import SimArm
from shared.errors import EtdeepcError
from shared.validate import finite_array

MAX_ANGLE_DEG = 30.0  # largest angle between a measured and a predicted displacement taken for a match
SCALE_RANGE = (0.5, 2.0)  # measured / predicted length taken for the twin's step size
MIN_MOVE_MM = 1.0  # a measured displacement shorter than this is no direction
SIGNED_PERMUTATIONS = tuple(
    np.diag(signs)[list(order)] for order in itertools.permutations(range(3))
    for signs in itertools.product((1.0, -1.0), repeat=3))


class ArmCheckError(EtdeepcError):
    """The check could not measure the arm (no fresh pose of a hold)."""


def tendon_pulls(pull_steps: float) -> np.ndarray:
    """(3, 3) commands, steps: row i pulls tendon i alone by ``pull_steps``."""
    return pull_steps * np.eye(3)


def predicted_moves(pulls: np.ndarray, params: ArmParams | None = None) -> np.ndarray:
    """(k, 3) displacements of the twin's noise-free tip from the straight pose under ``pulls`` (k, 3) steps, mm."""
    arm = SimArm(params or ArmParams())
    home, _ = arm.true_tip(np.zeros(3))
    return np.array([arm.true_tip(pull)[0] - home for pull in pulls])


def axes_text(matrix: np.ndarray) -> str:
    """The axis mapping string of a (3, 3) signed permutation, e.g. ``"x,-z,y"`` (inverse of
    :func:`shared.hw.natnet_pose.axis_map`)."""
    parts = []
    for row in np.asarray(matrix):
        column = int(np.argmax(np.abs(row)))
        parts.append(("-" if row[column] < 0 else "") + "xyz"[column])
    return ",".join(parts)


def measure_moves(arm: Plant, pulls: np.ndarray, hold_steps: int, tail_steps: int,
                  on_step: Callable[[int, int], None] | None = None) -> np.ndarray:
    """(k, 3) tip displacements, mm: for each of ``pulls`` (k, 3) steps, hold home then the pull
    ``hold_steps`` control steps each and take the mean of the last ``tail_steps`` fresh poses of
    each hold; ends with the arm held home. ``on_step(done, total)`` follows the progress.

    Raises :class:`ArmCheckError` when a hold's tail has no fresh pose.
    """
    total, done = (2 * len(pulls) + 1) * hold_steps, 0

    def hold(steps: np.ndarray, what: str) -> np.ndarray:
        nonlocal done
        tips = []
        for k in range(hold_steps):
            measured = arm.step(steps)
            done += 1
            if on_step is not None:
                on_step(done, total)
            if k >= hold_steps - tail_steps and measured.fresh and measured.tip_mm is not None:
                tips.append(measured.tip_mm)
        if not tips:
            raise ArmCheckError(f"no fresh tip pose in the last {tail_steps} steps of {what}")
        return np.mean(tips, axis=0)

    arm.reset(None)
    moves = []
    for i, pull in enumerate(pulls):
        home = hold(np.zeros(3), f"the hold at home before pull {i + 1}")
        moves.append(hold(pull, f"pull {i + 1}") - home)
    hold(np.zeros(3), "the last hold at home")
    return np.array(moves)


@dataclass(frozen=True)
class AxisCheck:
    """Measured against predicted displacements, and what they say of the mocap's axes.

    Attributes:
        measured_mm: (k, 3) displacements the mocap measured, arm frame as mapped now, mm.
        predicted_mm: (k, 3) the twin's, mm.
        correction: (3, 3) the signed permutation that best maps ``measured_mm`` onto ``predicted_mm``.
        angles_deg: (k,) angle between each corrected measured displacement and its prediction, deg.
        scales: (k,) each measured displacement's length over its prediction's.
        axes: the mocap mapping with the correction applied (the given one when it is the identity);
            a fix only when the corrected angles are within :data:`MAX_ANGLE_DEG`.
    """

    measured_mm: np.ndarray
    predicted_mm: np.ndarray
    correction: np.ndarray
    angles_deg: np.ndarray
    scales: np.ndarray
    axes: str

    @property
    def mapping_ok(self) -> bool:
        """The given mapping needs no correction."""
        return bool(np.array_equal(self.correction, np.eye(3)))

    def problems(self) -> list[str]:
        """What is wrong, one sentence each; empty when the arm moves as the twin does."""
        if still := [i + 1 for i, m in enumerate(self.measured_mm) if np.linalg.norm(m) < MIN_MOVE_MM]:
            return [f"the tip moved less than {MIN_MOVE_MM:g} mm on pull(s) {still}: is the plant driving the arm, "
                    "and the mocap tracking its tip?"]  # no direction to compare
        found = []
        if np.any(self.angles_deg > MAX_ANGLE_DEG):
            found.append(f"displacements off the twin's by {_list(self.angles_deg, '.0f')} deg (more than "
                         f"{MAX_ANGLE_DEG:g}) under any axis mapping: check the tendons' wiring and order, and "
                         "how the arm is mounted against the mocap's axes")
        elif not self.mapping_ok:
            found.append(f"the displacements match the twin's with the axes permuted: use --natnet-axes {self.axes}")
        low, high = SCALE_RANGE
        if np.any((self.scales < low) | (self.scales > high)):
            found.append(f"displacements {_list(self.scales, '.2f')} times the twin's (outside {low:g}-{high:g}): "
                         "a motor step is not the twin's step (steps per revolution, microstepping)")
        return found


def check_axes(measured_mm: np.ndarray, predicted_mm: np.ndarray, axes: np.ndarray) -> AxisCheck:
    """Compare ``measured_mm`` (k, 3) with ``predicted_mm`` (k, 3) (mm) for a mocap mapped with
    ``axes`` ((3, 3) signed permutation, arm = axes @ mocap).

    The correction Q is the signed permutation that minimises sum ||Q m_i - p_i||^2 (as Q keeps
    lengths, the one that maximises sum p_i . Q m_i) among those that make the corrected mapping
    Q @ axes a rotation (determinant +1): the mocap's frame and the arm's are both right-handed.
    So the sideways displacements decide it, and the sign of the vertical axis does not hang on the
    small rise of the tip (0.7 mm for 400 steps).
    """
    measured = finite_array(measured_mm, "measured_mm", shape=(None, 3))
    predicted = finite_array(predicted_mm, "predicted_mm", shape=(len(measured), 3))
    handedness = round(np.linalg.det(axes))
    candidates = [q for q in SIGNED_PERMUTATIONS if round(np.linalg.det(q)) == handedness]
    correction = max(candidates, key=lambda q: float(np.sum(predicted * (measured @ q.T))))
    corrected = measured @ correction.T
    lengths = np.linalg.norm(corrected, axis=1) * np.linalg.norm(predicted, axis=1)
    cosines = np.sum(corrected * predicted, axis=1) / np.maximum(lengths, 1e-12)
    return AxisCheck(measured_mm=measured, predicted_mm=predicted, correction=correction,
                     angles_deg=np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0))),
                     scales=np.linalg.norm(measured, axis=1) / np.linalg.norm(predicted, axis=1),
                     axes=axes_text(correction @ axes))


def _list(values: np.ndarray, spec: str) -> str:
    return "[" + ", ".join(format(float(v), spec) for v in values) + "]"
