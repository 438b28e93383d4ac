"""Closed-loop behaviour of the event-triggered controller on the twin."""

import numpy as np
import pytest

from shared.arm.params import ArmParams
from shared.arm.plant import TipMeasurement
from shared.arm.twin import SimArm
from shared.controller import build_controller
from shared.deepc.plan import Plan
from shared.episode import EpisodeLog, run_episode, twin_episode
from shared.errors import InputError, SolverError
from shared.metrics import rmse_mm, rmse_window, stage_reward
from shared.policy_spec import parse_policy
from shared.references import circle, multistep
from shared.trigger import tuning
from shared.trigger.loop import EventTriggeredLoop
from shared.trigger.policies import LearnedPolicy, PeriodicPolicy, ThresholdPolicy


def _run(controller, policy, reference, seed=0, rho=0.5):
    return run_episode(SimArm(ArmParams(), seed=seed), controller.loop(), policy, reference, rho=rho, seed=seed)


def test_periodic_deepc_tracks_the_circle(controller, params):
    log = _run(controller, PeriodicPolicy(), circle(params))
    m = log.metrics()
    assert m["trigger_rate"] == 1.0 and m["steps"] == 200
    assert 0.12 < m["rmse_mm"] < 0.17  # paper: 0.144 mm
    err = np.linalg.norm(np.array(log.y_mm) - circle(params), axis=1)
    assert err[:5].mean() > 1.0 > err[-50:].max()  # the start transient dies out


def test_threshold_triggers_less_at_some_cost(controller, params):
    periodic = _run(controller, PeriodicPolicy(), circle(params)).metrics()
    thresh = _run(controller, ThresholdPolicy(0.235), circle(params)).metrics()
    assert 0.35 < thresh["trigger_rate"] < 0.6  # reference: ~44.5 %
    assert periodic["rmse_mm"] < thresh["rmse_mm"] < 0.3  # reference: 0.240 mm


def test_supervisor_never_lets_the_buffer_run_dry(controller, params):
    never = ThresholdPolicy(1e9)  # a policy that never asks
    log = _run(controller, never, multistep(params))
    solved = np.array(log.solved)
    assert solved[0] and not any(log.proposed)
    gaps = np.diff(np.flatnonzero(solved))
    assert gaps.max() == 25 and set(log.reasons[1:]) <= {"skip", "horizon"}  # N - 1 = 24 reuses
    assert log.metrics()["trigger_rate"] == pytest.approx(8 / 200)


def test_reward_uses_the_action_after_the_override(controller, params):
    rho = 2.0
    log = _run(controller, ThresholdPolicy(1e9), circle(params), rho=rho)
    y, r = np.array(log.y_mm), circle(params)
    expected = [stage_reward(r[t] - y[t], log.solved[t], rho) for t in range(200)]
    assert log.rewards == pytest.approx(expected)
    assert log.rewards[0] == pytest.approx(-(3.33 * np.sum((r[0] - y[0]) ** 2) + rho))


def test_failed_solves_hold_the_buffer_then_force_a_retry(controller, params):
    calls = {"n": 0}

    def flaky(u_ini, y_ini, ref):
        calls["n"] += 1
        if calls["n"] in (3, 4):
            raise SolverError("injected failure")
        return controller.solver.solve(u_ini, y_ini, ref)

    loop = EventTriggeredLoop(flaky, controller.model.config)
    arm, ref = SimArm(ArmParams(), seed=0), circle(params, 40)
    loop.reset(arm.reset(0).tip_mm, ref[0])
    outcomes = []
    for t in range(40):
        outcome = loop.step(ref, t, proposed=True)
        outcomes.append(outcome)
        loop.observe(arm.step(outcome.command).tip_mm, ref[t])
    second_plan = np.rint(outcomes[1].plan.u_steps)
    assert [o.decision.reason for o in outcomes[2:6]] == ["policy", "failed", "failed", "policy"]
    assert outcomes[2].solve_error == "injected failure" and outcomes[2].plan is None
    # while the solver fails the loop keeps feeding the last good plan
    assert np.array_equal(outcomes[2].command, second_plan[1])
    assert np.array_equal(outcomes[3].command, second_plan[2])
    assert outcomes[4].plan is not None and outcomes[4].solve_error is None


def test_solver_absent_from_the_start_holds_the_rest_pose(controller, params):
    def absent(*_):
        raise TimeoutError("no solver")

    loop = EventTriggeredLoop(absent, controller.model.config)
    log = run_episode(SimArm(ArmParams(), seed=0), loop, PeriodicPolicy(), circle(params, 10))
    assert all(np.array_equal(c, np.zeros(3)) for c in log.commands)
    assert log.failures == 10 and log.reasons == ["empty"] * 10  # no plan ever arrived


def test_closed_loop_is_the_same_with_either_backend(small_dataset, small_config, params):
    ref = circle(params, 40)
    fast = build_controller(small_dataset, small_config, "fast")
    other = build_controller(small_dataset, small_config, "clarabel")
    a, b = _run(fast, PeriodicPolicy(), ref), _run(other, PeriodicPolicy(), ref)
    commands_a, commands_b = np.array(a.commands), np.array(b.commands)
    # Plans can differ by a fraction of a step in flat directions of the cost; rounding then
    # differs by at most one step, and the closed loops stay close (here they are equal).
    assert np.abs(commands_a - commands_b).max() <= 1
    assert abs(a.metrics()["rmse_full_mm"] - b.metrics()["rmse_full_mm"]) < 0.005


def test_rmse_windows():
    y = np.zeros((200, 3))
    r = np.zeros((200, 3))
    r[:56, 0] = 10.0
    assert rmse_mm(y, r) == 0.0
    assert rmse_mm(y, r, None) == pytest.approx(np.sqrt(56 * 100 / 200))
    assert rmse_mm(y[:100], r[:100]) == pytest.approx(np.sqrt(56 * 100 / 100))  # shorter than the window: all
    assert (rmse_window(200), rmse_window(100), rmse_window(200, None)) == (144, 100, 200)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), "0.2", None, True])
def test_bad_thresholds_name_the_field(bad):
    with pytest.raises(InputError) as info:
        ThresholdPolicy(bad)
    assert info.value.field == "threshold_mm"


def test_a_bad_policy_spec_is_named_policy_whatever_part_is_wrong(tmp_path):
    junk = tmp_path / "junk.zip"
    junk.write_text("not a zip archive")
    for spec, detail in (("threshold:-1", "threshold_mm: "), (str(junk), f"{junk}: not a policy file")):
        with pytest.raises(InputError) as info:
            parse_policy(spec)
        assert info.value.field == "policy" and detail in str(info.value)


def test_the_reward_charges_rho_only_for_steps_that_solved():
    error = np.array([0.1, -0.2, 0.3])
    assert stage_reward(error, False, 5.0) == pytest.approx(-3.33 * 0.14)
    assert stage_reward(error, True, 5.0) == pytest.approx(-3.33 * 0.14 - 5.0)
    assert stage_reward(error, True, 5.0, weight=1.0) == pytest.approx(-0.14 - 5.0)


def test_episode_metrics_sum_times_and_rewards_and_count_effective_solves():
    reference = np.zeros((200, 3))
    log = EpisodeLog(reference=reference)
    for t in range(200):
        log.y_mm.append(np.array([1.0 if t < 56 else 0.0, 0.0, 0.0]))
        log.proposed.append(False)
        log.solved.append(t % 4 == 0)
        log.solve_time_s.append(0.01 if t % 4 == 0 else 0.0)
        log.rewards.append(-0.5)
    m = log.metrics()
    assert m["decision_time_s"] == pytest.approx(0.5) and m["return"] == pytest.approx(-100.0)
    assert m["trigger_rate"] == 0.25 and m["solves"] == 50
    assert m["rmse_mm"] == 0.0 and m["rmse_full_mm"] == pytest.approx(np.sqrt(56 / 200))


class _StillPlant:
    """A plant that never moves: the straight pose whatever the command."""

    def reset(self, seed=None):
        return TipMeasurement(np.array([0.0, 0.0, -93.0]), fresh=True, fk_branch=None)

    def step(self, steps):
        return self.reset()

    def close(self):
        pass


def _rest_plan(config):
    def solve(u_ini, y_ini, ref):
        return Plan(np.zeros((config.horizon, 3)), np.tile([0.0, 0.0, -93.0], (config.horizon, 1)), 0, "rest", 0)
    return solve


def test_the_episode_seed_reseeds_the_policy(small_config):
    seeds = []
    policy = LearnedPolicy(lambda observation: 0, reseed=seeds.append)
    loop = EventTriggeredLoop(_rest_plan(small_config), small_config)
    run_episode(_StillPlant(), loop, policy, np.tile([0.0, 0.0, -90.0], (5, 1)), seed=17)
    run_episode(_StillPlant(), loop, policy, np.tile([0.0, 0.0, -90.0], (5, 1)), seed=18)
    assert seeds == [17, 18]


def test_twin_episode_uses_the_given_solve_call_and_arm_parameters(controller):
    calls = []

    def rest(u_ini, y_ini, ref):
        calls.append(len(ref))
        return _rest_plan(controller.model.config)(u_ini, y_ini, ref)

    quiet = ArmParams(noise_std_mm=0.0)
    log = twin_episode(controller, PeriodicPolicy(), circle(quiet, 5), seed=3, rho=0.5, solve=rest, params=quiet)
    assert calls == [25] * 5
    assert all(y.tolist() == [0.0, 0.0, -93.0] for y in log.y_mm)  # noise-free straight pose


def test_input_bounds_beyond_the_actuator_are_refused_before_the_episode(small_dataset, small_config):
    wide = build_controller(small_dataset, small_config.model_copy(update={"u_max_steps": 5000.0}), "fast")
    with pytest.raises(InputError, match=r"^u_max_steps: 5000 is beyond the actuator range \+-3200 steps"):
        twin_episode(wide, PeriodicPolicy(), circle(ArmParams(), 5), seed=0, rho=0.5)
    short = ArmParams().model_copy(update={"actuator": ArmParams().actuator.model_copy(update={"max_abs_steps": 1000})})
    with pytest.raises(InputError) as info:  # the default bounds are +-1200
        twin_episode(build_controller(small_dataset, small_config, "fast"), PeriodicPolicy(), circle(short, 5),
                     seed=0, rho=0.5, params=short)
    assert info.value.field == "u_min_steps"


def test_threshold_tuning_reports_the_rmse_over_the_last_period(monkeypatch):
    def episode(controller, policy, reference, seed, rho):
        log = EpisodeLog(reference=reference)
        for t in range(200):  # a 1 mm start transient, then 0.1 mm
            log.y_mm.append(np.array([1.0 if t < 56 else 0.1, 0.0, 0.0]))
            log.solved.append(t % 4 == 0)
        return log

    monkeypatch.setattr(tuning, "twin_episode", episode)
    rate, rmse = tuning.mean_rate(None, 0.2, np.zeros((200, 3)), [0, 1])
    assert rate == 0.25 and rmse == pytest.approx(0.1)  # the transient is outside the 144-step window
