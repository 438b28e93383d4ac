"""Does the mocap see the arm move as the arm frame has it? Pull each tendon alone and compare.

Pulling tendon i alone by p steps bends the arm towards it: the twin predicts the tip's
displacement (sideways along the tendon's direction, 0, 120 or 240 deg, and a small rise). The
measured displacements are compared with those predictions:

* matched by a rotation of the axes other than the identity (a signed permutation of
  determinant 1: both frames are right-handed): the mocap's axis mapping (``--natnet-axes``) is
  off by it, and the mapping that corrects it is named;
* matched by none: turned sideways beyond :data:`MAX_TURN_DEG` whatever the permutation (about
  30 deg: the tendons in a cyclic order against the twin's; else the arm mounted turned against
  the mocap's axes), or mirrored, which no rotation undoes and shows as a tip that sinks
  (tendons 2 and 3 swapped);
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
from shared.errors import EtdeepcError, InputError
from shared.validate import finite_array

MAX_TURN_DEG = 15.0  # largest sideways turn between a measured and a predicted displacement taken for a match
SCALE_RANGE = (0.5, 2.0)  # measured / predicted length taken for the twin's step size
MIN_MOVE_FRACTION = 0.2  # a displacement shorter than this part of the twin's is no direction
MIN_RISE_MM = 0.2  # a pull must raise the twin's tip this much, so that up can be told from down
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
        correction: (3, 3) the rotation among the signed permutations that best maps ``measured_mm``
            onto ``predicted_mm`` (see :func:`check_axes`).
        turns_deg: (k,) sideways (x-y) turn from each prediction to its corrected measurement,
            counter-clockwise seen from above, deg.
        scales: (k,) each measured displacement's length over its prediction's.
        rise_mm: the mean vertical displacement of the corrected measurements, mm (the twin's tip
            rises as the arm bends: ``predicted_mm[:, 2]`` > 0).
        axes: the mocap mapping with the correction applied (the given one when it is the
            identity); a fix only when :meth:`problems` names it.
    """

    measured_mm: np.ndarray
    predicted_mm: np.ndarray
    correction: np.ndarray
    turns_deg: np.ndarray
    scales: np.ndarray
    rise_mm: float
    axes: str

    @property
    def mapping_ok(self) -> bool:
        """The given mapping needs no correction."""
        return bool(np.array_equal(self.correction, np.eye(3)))

    def problems(self) -> list[str]:
        """What is wrong, one sentence each; empty when the arm moves as the twin does."""
        if still := [i + 1 for i, s in enumerate(self.scales) if s < MIN_MOVE_FRACTION]:
            return [f"the tip moved less than {MIN_MOVE_FRACTION:g} of the twin's move on pull(s) {still}: is the "
                    "plant driving the arm, and the mocap tracking its tip?"]  # no direction to compare
        found = []
        if self.rise_mm < 0:
            found.append(f"the tip sinks ({self.rise_mm:.2f} mm) where the twin's rises, under every rotation of the "
                         "axes: tendons 2 and 3 are swapped against the twin's (a mirrored order), or --axes is not "
                         "the mocap's mapping")
        elif np.any(np.abs(self.turns_deg) > MAX_TURN_DEG):
            found.append(f"displacements turned {_list(self.turns_deg, '+.1f')} deg about the arm's axis from the "
                         f"twin's (more than {MAX_TURN_DEG:g}) under the best mapping {self.axes}: near +-30 deg the "
                         "tendons are in a cyclic order against the twin's (tendon 1 where its 2 is), else the arm is "
                         "mounted turned against the mocap's axes")
        elif not self.mapping_ok:
            found.append(f"the displacements match the twin's with the axes permuted: use --natnet-axes {self.axes}, "
                         "then calibrate the offset again (it is added after the mapping)")
        low, high = SCALE_RANGE
        if np.any((self.scales < low) | (self.scales > high)):
            found.append(f"displacements {_list(self.scales, '.2f')} times the twin's (outside {low:g}-{high:g}): "
                         "a motor step is not the twin's step (steps per revolution, microstepping), or the holds "
                         "are too short for the steppers")
        return found


def check_axes(measured_mm: np.ndarray, predicted_mm: np.ndarray, axes: np.ndarray) -> AxisCheck:
    """Compare ``measured_mm`` (k, 3) with ``predicted_mm`` (k, 3) (mm) for a mocap mapped with
    ``axes`` ((3, 3) signed permutation, arm = axes @ mocap).

    The correction Q is the signed permutation that minimises sum ||Q m_i - p_i||^2 (as Q keeps
    lengths, the one that maximises sum p_i . Q m_i) among those that make the corrected mapping
    Q @ axes a rotation (determinant +1): the mocap's frame and the arm's are both right-handed,
    so a fit that needs a mirror (tendons 2 and 3 swapped, or ``axes`` not the mocap's mapping)
    shows as a tip that sinks. Turns are taken sideways only: the real arm's rise may differ in
    size from the twin's, not in sign.
    """
    measured = finite_array(measured_mm, "measured_mm", shape=(None, 3))
    predicted = finite_array(predicted_mm, "predicted_mm", shape=(len(measured), 3))
    handedness = round(np.linalg.det(axes))
    candidates = [q for q in SIGNED_PERMUTATIONS if round(np.linalg.det(q)) == handedness]
    correction = max(candidates, key=lambda q: float(np.sum(predicted * (measured @ q.T))))
    corrected = measured @ correction.T
    (px, py), (cx, cy) = predicted[:, :2].T, corrected[:, :2].T
    turns = np.arctan2(px * cy - py * cx, px * cx + py * cy)
    return AxisCheck(measured_mm=measured, predicted_mm=predicted, correction=correction,
                     turns_deg=np.degrees(turns),
                     scales=np.linalg.norm(measured, axis=1) / np.linalg.norm(predicted, axis=1),
                     rise_mm=float(np.mean(corrected[:, 2])), axes=axes_text(correction @ axes))


def check_pulls(pull_steps: float, params: ArmParams | None = None) -> np.ndarray:
    """:func:`tendon_pulls` of ``pull_steps``, refused (:class:`InputError` naming ``pull_steps``)
    outside the actuator's range or when the twin's tip would rise less than :data:`MIN_RISE_MM`,
    too little to tell up from down."""
    params = params or ArmParams()
    if not 0 < pull_steps <= params.actuator.max_abs_steps:
        raise InputError("pull_steps", f"{pull_steps:g} is outside (0, {params.actuator.max_abs_steps:g}] steps")
    pulls = tendon_pulls(pull_steps)
    if (rise := float(np.min(predicted_moves(pulls, params)[:, 2]))) < MIN_RISE_MM:
        raise InputError("pull_steps", f"{pull_steps:g} steps raise the twin's tip {rise:.2f} mm, less than "
                                       f"{MIN_RISE_MM:g} mm: too little to tell up from down; pull further")
    return pulls


def _list(values: np.ndarray, spec: str) -> str:
    return "[" + ", ".join(format(float(v), spec) for v in values) + "]"
