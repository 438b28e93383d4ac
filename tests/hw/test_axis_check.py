"""The arm check: tendon pulls measured through a mocap, against the twin's displacements."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.cli.check_arm import hold_steps
from shared.arm.params import ArmParams
from shared.arm.plant import TipMeasurement
from shared.arm.twin import SimArm
from shared.errors import InputError
from shared.hw.axis_check import (
    SIGNED_PERMUTATIONS,
    ArmCheckError,
    axes_text,
    check_axes,
    check_pulls,
    measure_moves,
    predicted_moves,
    tendon_pulls,
)
from shared.hw.natnet_pose import axis_map

PULLS = tendon_pulls(400.0)
HOME = np.array([0.0, 0.0, -93.0])
CYCLIC = [1, 2, 0]  # tendon 1 is wired where the twin's 2 is, 2 where its 3 is, 3 where its 1 is
MIRRORED = [0, 2, 1]  # tendons 2 and 3 swapped


class SeenArm:
    """The twin seen through a mocap: its tip turned by ``view`` (3, 3) about the straight tip. Its
    motors are ``wiring`` (motor i drives the twin's tendon wiring[i]), and their steps scaled by
    ``step_scale`` (a motor step of another size) or, ``driven`` False, not applied at all."""

    def __init__(self, view: np.ndarray | None = None, step_scale: float = 1.0, driven: bool = True,
                 fresh: bool = True, seed: int = 0, wiring: list[int] | None = None) -> None:
        self.arm, self.step_scale, self.driven, self.fresh = SimArm(ArmParams(), seed=seed), step_scale, driven, fresh
        self.view = np.eye(3) if view is None else view
        self.wiring = [0, 1, 2] if wiring is None else wiring
        self.calls: list[str | np.ndarray] = []  # "reset", or the steps of a command

    def _seen(self, measured: TipMeasurement) -> TipMeasurement:
        return replace(measured, tip_mm=HOME + self.view @ (measured.tip_mm - HOME), fresh=self.fresh)

    def reset(self, seed: int | None = None) -> TipMeasurement:
        self.calls.append("reset")
        return self._seen(self.arm.reset(seed))

    def step(self, steps: np.ndarray) -> TipMeasurement:
        self.calls.append(steps)
        tendons = np.zeros(3)
        tendons[self.wiring] = steps
        return self._seen(self.arm.step(tendons * self.step_scale if self.driven else np.zeros(3)))


def turned(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def check(arm: SeenArm, axes: str = "x,y,z", pulls: np.ndarray = PULLS):
    return check_axes(measure_moves(arm, pulls, hold_steps=3, tail_steps=2), predicted_moves(pulls), axis_map(axes))


def test_every_signed_permutation_reads_back_as_the_mapping_it_came_from() -> None:
    texts = {axes_text(q) for q in SIGNED_PERMUTATIONS}
    assert len(texts) == 48
    assert all(axes_text(axis_map(text)) == text for text in texts)


def test_an_arm_seen_as_the_twin_is_passes_after_a_reset_with_home_between_the_pulls() -> None:
    arm = SeenArm()
    result = check(arm)
    assert result.mapping_ok and result.problems() == [] and result.axes == "x,y,z"
    assert np.all(np.abs(result.turns_deg) < 1.0) and np.allclose(result.scales, 1.0, atol=0.02)  # noise: 0.02 mm
    assert result.rise_mm == pytest.approx(0.68, abs=0.05)
    assert arm.calls[0] == "reset" and len(arm.calls) == 1 + 7 * 3
    sent = np.array(arm.calls[1:])
    assert not sent[:3].any() and np.array_equal(sent[3:6], np.tile(PULLS[0], (3, 1))), "home, then the first pull"
    assert not sent[-3:].any(), "it ends at home"


@pytest.mark.parametrize("mocap_axes", ["y,x,z", "x,-z,y", "-x,-y,z", "x,y,-z", "y,-x,z"])
def test_a_wrong_axis_mapping_is_named_with_the_one_that_corrects_it(mocap_axes) -> None:
    """The mocap maps with ``mocap_axes`` what it should map with x,y,z: the arm is seen through it."""
    result = check(SeenArm(view=axis_map(mocap_axes)), mocap_axes)
    assert not result.mapping_ok and result.axes == "x,y,z"
    assert result.problems() == ["the displacements match the twin's with the axes permuted: use --natnet-axes x,y,z, "
                                 "then calibrate the offset again (it is added after the mapping)"]
    assert np.all(np.abs(result.turns_deg) < 1.0)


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


def test_mirrored_wiring_or_a_left_handed_mapping_shows_as_a_sinking_tip_not_as_a_fix() -> None:
    [mirrored] = check(SeenArm(wiring=MIRRORED)).problems()
    assert mirrored.startswith("the tip sinks (-0.") and "tendons 2 and 3 are swapped" in mirrored
    [left_handed] = check(SeenArm(view=axis_map("x,z,y"))).problems()  # --axes left out: taken for x,y,z
    assert "or --axes is not the mocap's mapping" in left_handed


@pytest.mark.parametrize("seed", range(3))
def test_cyclic_wiring_or_a_turned_mount_is_named_whatever_the_noise(seed) -> None:
    [cyclic] = check(SeenArm(wiring=CYCLIC, seed=seed)).problems()
    assert "turned [" in cyclic and "the tendons are in a cyclic order" in cyclic
    for deg in (25.0, 45.0, 120.0):
        [turned_arm] = check(SeenArm(view=turned(deg), seed=seed)).problems()
        assert "deg about the arm's axis" in turned_arm, deg
    assert check(SeenArm(view=turned(10.0), seed=seed)).problems() == [], "10 deg is within the match"
    quarter = check(SeenArm(view=turned(90.0), seed=seed))  # a quarter turn is a mapping
    assert quarter.axes == "y,-x,z" and "use --natnet-axes y,-x,z" in quarter.problems()[0]  # turns it back


def test_another_step_size_or_a_still_tip_is_named() -> None:
    pulls = tendon_pulls(300.0)
    for scale, says in ((3.0, "[2.9"), (0.3, "[0.29")):
        [other] = check(SeenArm(step_scale=scale), pulls=pulls).problems()
        assert "a motor step is not the twin's step" in other and says in other, scale
    problems = check(SeenArm(driven=False)).problems()
    assert problems == ["the tip moved less than 0.2 of the twin's move on pull(s) [1, 2, 3]: is the plant driving "
                        "the arm, and the mocap tracking its tip?"]


def test_a_hold_without_a_fresh_pose_ends_the_measurement() -> None:
    with pytest.raises(ArmCheckError, match="no fresh tip pose in the last 2 steps of the hold at home before pull 1"):
        measure_moves(SeenArm(fresh=False), PULLS, 3, 2)


def test_the_twin_predicts_a_sideways_pull_towards_each_tendon_and_a_rise() -> None:
    moves = predicted_moves(PULLS)
    directions = np.degrees(np.arctan2(moves[:, 1], moves[:, 0])) % 360
    np.testing.assert_allclose(directions, [0.0, 120.0, 240.0], atol=1e-6)
    assert np.all(moves[:, 2] > 0.6) and np.all(np.linalg.norm(moves[:, :2], axis=1) > 9.0)


def test_pulls_out_of_range_or_too_small_to_tell_up_are_refused() -> None:
    for bad in (0.0, -100.0, 3201.0):
        with pytest.raises(InputError, match=r"pull_steps: .* is outside \(0, 3200\] steps"):
            check_pulls(bad)
    with pytest.raises(InputError, match="pull_steps: 100 steps raise the twin's tip 0.04 mm"):
        check_pulls(100.0)
    assert np.array_equal(check_pulls(400.0), PULLS)


def test_holds_last_long_enough_for_the_steppers_to_arrive_and_settle() -> None:
    # 400 steps at the firmware's 100 steps/s and 500 steps/s^2: 4.2 s, then 0.5 s to settle
    assert hold_steps(400.0, 4.0, 100.0, 500.0) == (25, 6)  # 19 steps = 4.75 s before the tail
    assert hold_steps(400.0, 4.0, 1600.0, 8000.0) == (5, 1)  # 0.45 s: 4 steps = 1.0 s
    assert hold_steps(400.0, 4.0, 100.0, 500.0, hold_s=7.0) == (28, 7)
    with pytest.raises(InputError, match=r"hold_s: 6 s leaves 4.50 s before the averaged last quarter, less than the "
                                         r"4.20 s a 400-step move takes"):
        hold_steps(400.0, 4.0, 100.0, 500.0, hold_s=6.0)
