"""The firmware's protocol (:mod:`shared.hw.arduino`) and the stepper motion of its twin
(:mod:`shared.hw.stepper_motion`), as pure functions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.errors import EtdeepcError, InputError
from shared.hw.arduino import EchoFormatError, encode_target, move_time, parse_echo, round_target
from shared.hw.stepper_motion import Stepper, plan


@pytest.mark.parametrize(("target", "expected"), [
    ((0.0, 0.0, 0.0), b"0,0,0+"),
    ((100.4, -200.6, 3.0), b"100,-201,3+"),
    (np.array([2.5, 3.5, -0.5]), b"2,4,0+"),  # half to even, and no "-0"
    ([3200, -3200, 1], b"3200,-3200,1+"),
])
def test_a_target_is_sent_as_rounded_integers(target, expected) -> None:
    assert encode_target(target) == expected
    assert parse_echo(expected) == round_target(target)


@pytest.mark.parametrize("target", [(1.0, 2.0), (1.0, 2.0, 3.0, 4.0), [[1.0, 2.0, 3.0]], (1.0, math.nan, 0.0),
                                    (math.inf, 0.0, 0.0), ("a", 0, 0)])
def test_a_target_that_is_not_a_finite_3_vector_is_refused(target) -> None:
    with pytest.raises(InputError) as caught:
        encode_target(target, "motor_steps")
    assert caught.value.field == "motor_steps"


@pytest.mark.parametrize(("line", "expected"), [
    (b"1,2,3\r\n", (1, 2, 3)),
    (b"-10, 20 ,-30+\n", (-10, 20, -30)),
    (b"  0,0,0  ", (0, 0, 0)),
    (b"+5,6,7+\r\n", (5, 6, 7)),
])
def test_an_echo_tolerates_spaces_plus_and_line_ends(line, expected) -> None:
    assert parse_echo(line) == expected


@pytest.mark.parametrize("line", [b"", b"ready\r\n", b"1,2\r\n", b"1,2,3,4\n", b"1.5,2,3\n", b"1,,3\n",
                                  b"\xff\xfe,1,2\n"])
def test_a_line_that_is_not_three_integers_is_an_error_naming_it(line) -> None:
    with pytest.raises(EchoFormatError) as caught:
        parse_echo(line)
    assert isinstance(caught.value, EtdeepcError) and caught.value.line == line
    assert repr(line) in str(caught.value)


def test_move_time_of_a_triangle_and_a_trapezoid() -> None:
    # 100 steps/s and 500 steps/s^2 reach the top speed over 20 steps (10 speeding up, 10 slowing down)
    assert move_time(20.0) == pytest.approx(0.4)
    assert move_time(5.0) == pytest.approx(2.0 * math.sqrt(5.0 / 500.0))  # triangle
    assert move_time(-120.0) == pytest.approx(120.0 / 100.0 + 100.0 / 500.0)  # trapezoid; the sign does not matter
    assert move_time(0.0) == 0.0
    assert move_time(400.0, 2000.0, 20000.0) == pytest.approx(0.3)
    lengths = np.linspace(0.0, 60.0, 61)
    assert np.all(np.diff([move_time(d) for d in lengths]) > 0), "longer moves take longer, continuously"


@pytest.mark.parametrize(("args", "field"), [((float("nan"),), "distance_steps"),
                                             ((1.0, 0.0, 1.0), "max_speed_steps_s"),
                                             ((1.0, 1.0, -1.0), "accel_steps_s2")])
def test_move_time_refuses_what_is_no_motion(args, field) -> None:
    with pytest.raises(InputError) as caught:
        move_time(*args)
    assert caught.value.field == field


def sampled(stepper: Stepper, t0: float, t1: float, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    times = np.arange(t0, t1, dt)
    return times, np.array([stepper.state(t)[0] for t in times])


def assert_within_limits(positions: np.ndarray, dt: float, max_speed: float, accel: float) -> None:
    speed = np.diff(positions) / dt
    assert np.max(np.abs(speed)) <= max_speed * (1 + 1e-9)
    assert np.max(np.abs(np.diff(speed) / dt)) <= accel * (1 + 1e-6)


@pytest.mark.parametrize("distance", [3.0, 20.0, 150.0, -75.0])
def test_a_move_from_rest_takes_move_time_within_the_limits(distance) -> None:
    stepper = Stepper(100.0, 500.0)
    stepper.move_to(distance, 0.0)
    duration = move_time(distance)
    _, positions = sampled(stepper, 0.0, duration + 0.1)
    assert_within_limits(positions, 1e-3, 100.0, 500.0)
    assert stepper.state(duration) == (distance, 0.0)
    assert abs(stepper.state(duration - 0.01)[0] - distance) > 1e-4, "not there before the profile's end"


def test_a_new_target_behind_a_moving_stepper_brakes_then_reverses() -> None:
    stepper = Stepper(100.0, 500.0)
    stepper.move_to(200.0, 0.0)
    _, before = sampled(stepper, 0.0, 0.5)
    position, speed = stepper.state(0.5)
    assert speed == pytest.approx(100.0)  # cruising
    stepper.move_to(0.0, 0.5)  # the state now is the same, speed included
    _, after = sampled(stepper, 0.5, 3.0)
    positions = np.concatenate([before, after])
    assert_within_limits(positions, 1e-3, 100.0, 500.0)
    assert positions.max() == pytest.approx(position + 100.0**2 / (2 * 500.0), abs=1e-6)  # the braking overshoot
    assert stepper.state(3.0) == (0.0, 0.0)


def test_a_target_too_close_to_stop_for_overshoots_and_comes_back() -> None:
    segments = plan(0.0, 100.0, 2.0, 0.0, 100.0, 500.0)  # 10 steps needed to stop
    assert segments[0].accel == -500.0 and segments[0].duration_s == pytest.approx(0.2)
    end = segments[-1]
    assert end.at(end.start_s + end.duration_s) == pytest.approx((2.0, 0.0))
    assert plan(5.0, 0.0, 5.0, 0.0, 100.0, 500.0) == []
