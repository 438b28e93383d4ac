"""Tip geometry, actuator mapping and workspace checks against independent formulas."""

import math

import numpy as np
import pytest

from shared.arm.kinematics import (
    check_steps,
    lengths_from_steps,
    pose_from_tip,
    steps_from_lengths,
    tip_from_pose,
    workspace_distance,
)
from shared.errors import InputError


@pytest.mark.parametrize("theta_deg,g_deg", [(45, 0), (10, 130), (60, -75), (1e-6, 20)])
def test_tip_matches_constant_curvature_formula(theta_deg, g_deg):
    theta, g, length = math.radians(theta_deg), math.radians(g_deg), 93.0
    radius = length / theta
    expected = (radius * (1 - math.cos(theta)) * math.cos(g), radius * (1 - math.cos(theta)) * math.sin(g),
                -radius * math.sin(theta))
    assert np.allclose(tip_from_pose(theta, g, length), expected, atol=1e-6)


def test_straight_pose_and_inverse():
    assert tip_from_pose(0.0, 1.0, 93.0) == pytest.approx((0.0, 0.0, -93.0))
    theta, g = math.radians(37.0), math.radians(-110.0)
    assert pose_from_tip(*tip_from_pose(theta, g, 93.0)) == pytest.approx((theta, g), abs=1e-12)


def test_circle_numbers_of_the_paper():
    x, y, z = tip_from_pose(math.pi / 4, 0.0, 93.0)
    assert math.hypot(x, y) == pytest.approx(34.68, abs=0.01)
    assert z == pytest.approx(-83.73, abs=0.01)


def test_actuator_mapping(params):
    mm_per_step = params.actuator.mm_per_step
    assert mm_per_step == pytest.approx(10 * math.pi / 3200)
    lengths = lengths_from_steps(np.array([100.0, -200.0, 0.0]), params.module, params.actuator)
    assert lengths == pytest.approx([93 - 100 * mm_per_step, 93 + 200 * mm_per_step, 93.0])
    assert steps_from_lengths(lengths, params.module, params.actuator) == pytest.approx([100, -200, 0])
    clipped = lengths_from_steps(np.array([3000.0, -3000.0, 0.0]), params.module, params.actuator)
    assert clipped[0] == pytest.approx(0.70 * 93) and clipped[1] == pytest.approx(1.15 * 93)


@pytest.mark.parametrize("bad,field_text", [([1.0, 2.0], "3 step"), ([np.nan, 0, 0], "non-finite"),
                                            ([0, 5000, 0], "actuator range"), ([np.inf, 0, 0], "non-finite")])
def test_bad_steps_are_rejected_with_the_field_name(params, bad, field_text):
    with pytest.raises(InputError, match=field_text) as info:
        check_steps(np.array(bad, dtype=float), params.actuator, field="command")
    assert info.value.field == "command"


@pytest.mark.parametrize("bad", [["a", "b", "c"], [1, [2], 3]])
def test_non_numeric_steps_are_rejected_with_the_field_name(params, bad):
    with pytest.raises(InputError, match="not 3 numbers") as info:
        check_steps(bad, params.actuator, field="command")
    assert info.value.field == "command"


def test_workspace_distance(params):
    on_surface = np.array(tip_from_pose(0.5, 1.0, 93.0))
    assert workspace_distance(on_surface, params)[0] == pytest.approx(0.0, abs=1e-9)
    off = on_surface + np.array([0.0, 0.0, 5.0])
    assert workspace_distance(off, params)[0] > 1.0
