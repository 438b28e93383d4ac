"""The digital twin and its opt-in non-ideal effects."""

import numpy as np
import pytest

from shared.arm.effects import NonIdealEffects
from shared.arm.fk import FKBranch
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.errors import InputError

COMMAND = np.array([917.0, -468.0, -399.0])


def test_reset_is_the_noise_free_straight_pose():
    arm = SimArm(seed=3)
    start = arm.reset(3)
    assert start.tip_mm.tolist() == [0.0, 0.0, -93.0] and start.fresh


def test_noise_is_seeded_and_has_the_documented_spread():
    params = ArmParams()
    a, b = SimArm(params, seed=7), SimArm(params, seed=7)
    tips_a = np.array([a.step(COMMAND).tip_mm for _ in range(400)])
    tips_b = np.array([b.step(COMMAND).tip_mm for _ in range(400)])
    assert np.array_equal(tips_a, tips_b)
    true_tip, _ = SimArm(params.model_copy(update={"noise_std_mm": 0.0})).true_tip(COMMAND)
    assert np.std(tips_a - true_tip, axis=0) == pytest.approx([0.02] * 3, rel=0.15)
    assert np.abs(np.mean(tips_a - true_tip, axis=0)).max() < 0.005


def test_branch_counter_flags_fallbacks():
    arm = SimArm(seed=0)
    arm.step(np.array([100.0, 100.0, 100.0]))
    measurement = arm.step(COMMAND)
    assert arm.branch_counts[FKBranch.LINEAR] == 1 and measurement.fk_branch.solved


def test_out_of_range_and_nan_commands_raise():
    arm = SimArm(seed=0)
    with pytest.raises(InputError, match="actuator range"):
        arm.step(np.array([4000.0, 0.0, 0.0]))
    with pytest.raises(InputError, match="non-finite"):
        arm.step(np.array([np.nan, 0.0, 0.0]))


def _quiet(**effects) -> SimArm:
    return SimArm(ArmParams(noise_std_mm=0.0), NonIdealEffects(**effects), seed=0)


def test_effects_off_by_default_reproduce_the_ideal_twin():
    assert not NonIdealEffects().active
    default = SimArm(ArmParams(noise_std_mm=0.0), seed=0)  # no effects given
    statics = SimArm(ArmParams(noise_std_mm=0.0), seed=0)  # its static tendon model alone
    for _ in range(3):  # no lag, rate limit, backlash, offset or latency: the commanded pose at once
        assert np.array_equal(default.step(COMMAND).tip_mm, statics.true_tip(COMMAND)[0])


def test_rate_limit_caps_the_motion_per_sample():
    arm = _quiet(max_rate_steps_per_s=400.0)  # 100 steps per 0.25 s sample
    arm.step(COMMAND)
    assert np.abs(arm._dynamics.motor).max() == pytest.approx(100.0)
    for _ in range(20):
        arm.step(COMMAND)
    assert arm._dynamics.motor == pytest.approx(COMMAND)


def test_first_order_lag():
    arm = _quiet(lag_time_constant_s=0.25)
    arm.step(COMMAND)
    assert arm._dynamics.motor == pytest.approx(COMMAND * (1 - np.exp(-1.0)))


def test_backlash_dead_band():
    arm = _quiet(backlash_steps=40.0)
    arm.step(np.array([100.0, 0.0, 0.0]))
    assert arm._dynamics.tendon[0] == pytest.approx(80.0)  # lags the motor by half the play
    arm.step(np.array([90.0, 0.0, 0.0]))  # reversing inside the play does not move the tendon
    assert arm._dynamics.tendon[0] == pytest.approx(80.0)
    arm.step(np.array([20.0, 0.0, 0.0]))
    assert arm._dynamics.tendon[0] == pytest.approx(40.0)


def test_latency_delays_measurements():
    delayed, ideal = _quiet(latency_samples=2), _quiet()
    seq = [COMMAND, COMMAND * 0.5, COMMAND * 0.2, COMMAND * 0.1]
    out_d = [delayed.step(c).tip_mm for c in seq]
    out_i = [ideal.step(c).tip_mm for c in seq]
    assert np.allclose(out_d[2], out_i[0]) and np.allclose(out_d[3], out_i[1])
    assert np.allclose(out_d[0], [0, 0, -93])


def test_dropout_holds_the_last_measurement_and_flags_it():
    arm = _quiet(dropout_prob=0.5)
    results = [arm.step(COMMAND * (k % 3) / 2) for k in range(60)]
    held = [k for k, m in enumerate(results) if not m.fresh]
    assert 10 < len(held) < 50
    for k in held:
        assert np.array_equal(results[k].tip_mm, results[k - 1].tip_mm) or k == 0


def test_switching_dropout_on_leaves_the_measurement_noise_as_it_was():
    """Noise and dropout draw from separate streams: a robustness run with dropout sees the noise
    the run without it saw, on every sample that gets through, and the noise is default_rng(seed)'s."""
    commands = [COMMAND * (k % 4) / 3 for k in range(80)]
    clean, lossy = SimArm(seed=3), SimArm(effects=NonIdealEffects(dropout_prob=0.3), seed=3)
    through = [(c.tip_mm, d.tip_mm) for c, d in ((clean.step(u), lossy.step(u)) for u in commands) if d.fresh]
    assert 40 < len(through) < 75
    assert all(np.array_equal(c, d) for c, d in through)
    ideal = _quiet()
    expected = ideal.step(commands[0]).tip_mm + np.random.default_rng(3).normal(0.0, ArmParams().noise_std_mm, 3)
    assert SimArm(seed=3).step(commands[0]).tip_mm == pytest.approx(expected, abs=1e-12)


def test_payload_offset():
    offset, ideal = _quiet(payload_offset_mm=(0.0, 1.0, -2.0)), _quiet()
    assert offset.step(COMMAND).tip_mm - ideal.step(COMMAND).tip_mm == pytest.approx([0.0, 1.0, -2.0])


def test_the_start_pose_carries_the_payload_offset_as_every_later_measurement_does():
    arm = _quiet(payload_offset_mm=(0.0, 1.0, -2.0), latency_samples=1)
    start = arm.reset(0).tip_mm
    assert start == pytest.approx([0.0, 1.0, -95.0])
    assert arm.step(np.zeros(3)).tip_mm == pytest.approx(start)  # delayed: the start pose again
    assert arm.step(np.zeros(3)).tip_mm == pytest.approx(start)  # the zero command, measured


def test_reset_with_a_seed_restarts_the_noise_stream():
    arm = SimArm(seed=0)
    first = [arm.step(COMMAND).tip_mm for _ in range(3)]
    arm.reset(0)
    again = [arm.step(COMMAND).tip_mm for _ in range(3)]
    arm.reset(1)
    other = arm.step(COMMAND).tip_mm
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(other, first[0])
