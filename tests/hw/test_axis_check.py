"""The arm check: tendon pulls measured through a mocap, against the twin's displacements."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from shared.arm.params import ArmParams
from shared.arm.plant import TipMeasurement
from shared.arm.twin import SimArm
from shared.hw.axis_check import (
    SIGNED_PERMUTATIONS,
    ArmCheckError,
    axes_text,
    check_axes,
    measure_moves,
    predicted_moves,
    tendon_pulls,
)
from shared.hw.natnet_pose import axis_map

PULLS = tendon_pulls(400.0)
HOME = np.array([0.0, 0.0, -93.0])


class SeenArm:
    """The twin seen through a mocap: its tip turned by ``view`` (3, 3) about the straight tip; commands
    scaled by ``step_scale`` (a motor step of another size) or, ``driven`` False, not applied at all."""

    def __init__(self, view: np.ndarray | None = None, step_scale: float = 1.0, driven: bool = True,
                 fresh: bool = True, seed: int = 0) -> None:
        self.arm, self.step_scale, self.driven, self.fresh = SimArm(ArmParams(), seed=seed), step_scale, driven, fresh
        self.view = np.eye(3) if view is None else view
        self.steps: list[np.ndarray] = []

    def _seen(self, measured: TipMeasurement) -> TipMeasurement:
        return replace(measured, tip_mm=HOME + self.view @ (measured.tip_mm - HOME), fresh=self.fresh)

    def reset(self, seed: int | None = None) -> TipMeasurement:
        return self._seen(self.arm.reset(seed))

    def step(self, steps: np.ndarray) -> TipMeasurement:
        self.steps.append(steps)
        return self._seen(self.arm.step(steps * self.step_scale if self.driven else np.zeros(3)))


def turned(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def check(arm: SeenArm, axes: str = "x,y,z"):
    return check_axes(measure_moves(arm, PULLS, hold_steps=3, tail_steps=2), predicted_moves(PULLS), axis_map(axes))


def test_every_signed_permutation_reads_back_as_the_mapping_it_came_from() -> None:
    texts = {axes_text(q) for q in SIGNED_PERMUTATIONS}
    assert len(texts) == 48
    assert all(axes_text(axis_map(text)) == text for text in texts)


def test_an_arm_seen_as_the_twin_is_passes_and_the_holds_go_home_between_pulls() -> None:
    arm = SeenArm()
    result = check(arm)
    assert result.mapping_ok and result.problems() == [] and result.axes == "x,y,z"
    assert np.all(result.angles_deg < 2.0) and np.allclose(result.scales, 1.0, atol=0.02)  # noise: 0.02 mm
    sent = np.array(arm.steps)
    assert len(sent) == 7 * 3 and np.array_equal(sent[3:6], np.tile(PULLS[0], (3, 1)))
    assert not sent[-3:].any(), "it ends at home"


@pytest.mark.parametrize("mocap_axes", ["y,x,z", "x,-z,y", "-x,-y,z", "x,y,-z"])
def test_a_wrong_axis_mapping_is_named_with_the_one_that_corrects_it(mocap_axes) -> None:
    """The mocap maps with ``mocap_axes`` what it should map with x,y,z: the arm is seen through it."""
    result = check(SeenArm(view=axis_map(mocap_axes)), mocap_axes)
    assert not result.mapping_ok and result.axes == "x,y,z"
    assert result.problems() == ["the displacements match the twin's with the axes permuted: use --natnet-axes x,y,z"]
    assert np.all(result.angles_deg < 2.0)


def test_the_vertical_axis_is_not_flipped_by_noise_on_a_small_rise() -> None:
    """20 steps raise the tip 0.002 mm, a tenth of the noise: the sideways moves and the handedness decide."""
    pulls = tendon_pulls(20.0)
    for seed in range(20):
        measured = measure_moves(SeenArm(seed=seed), pulls, 3, 1)
        assert check_axes(measured, predicted_moves(pulls), np.eye(3)).mapping_ok, seed


def test_the_corrected_mapping_composes_with_the_one_in_use() -> None:
    motive_view = axis_map("x,z,-y")  # what an arm-frame displacement looks like in Motive's Y-up frame
    wrong = "x,z,y"  # the sign of one axis missed: arm = wrong @ mocap
    seen = axis_map(wrong) @ motive_view
    result = check(SeenArm(view=seen), wrong)
    assert result.axes == "x,-z,y" and np.array_equal(axis_map(result.axes) @ motive_view, np.eye(3))


def test_an_arm_turned_against_the_mocap_or_another_step_size_or_a_still_tip_is_named() -> None:
    for deg in (45.0, 60.0):  # halfway to a permutation, and nearer one than the identity
        [turned_arm] = check(SeenArm(view=turned(deg))).problems()
        assert "under any axis mapping: check the tendons' wiring and order" in turned_arm
    assert check(SeenArm(view=turned(20.0))).problems() == [], "20 deg is within the match"
    [bigger] = check_axes(measure_moves(SeenArm(step_scale=4.0), tendon_pulls(100.0), 3, 2),
                          predicted_moves(tendon_pulls(100.0)), np.eye(3)).problems()
    assert "a motor step is not the twin's step" in bigger
    problems = check(SeenArm(driven=False)).problems()
    assert "the tip moved less than 1 mm on pull(s) [1, 2, 3]" in problems[0]


def test_a_hold_without_a_fresh_pose_ends_the_measurement() -> None:
    with pytest.raises(ArmCheckError, match="no fresh tip pose in the last 2 steps of the hold at home before pull 1"):
        measure_moves(SeenArm(fresh=False), PULLS, 3, 2)


def test_the_twin_predicts_a_sideways_pull_towards_each_tendon() -> None:
    moves = predicted_moves(PULLS)
    directions = np.degrees(np.arctan2(moves[:, 1], moves[:, 0])) % 360
    np.testing.assert_allclose(directions, [0.0, 120.0, 240.0], atol=1e-6)
    assert np.all(moves[:, 2] > 0) and np.all(np.linalg.norm(moves[:, :2], axis=1) > 5.0)
