"""SoftArmTrigger-v0: API checkers, reward and override, determinism, agreement with run_episode."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams
from shared.episode import twin_episode as episode
from shared.errors import InputError, SolverError
from shared.metrics import REWARD_WEIGHT
from shared.references import circle
from shared.rl import ENV_ID
from shared.rl.config import RandomisationConfig
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.randomisation import sample_effects
from shared.trigger.policies import ThresholdPolicy


def rollout(env: SoftArmTriggerEnv, act, **reset) -> tuple[list[float], list[dict], list[np.ndarray]]:
    obs, _ = env.reset(**reset)
    rewards, infos, observations = [], [], [obs]
    truncated = False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(act(obs))
        assert not terminated
        rewards.append(reward)
        infos.append(info)
        observations.append(obs)
    return rewards, infos, observations


@pytest.mark.parametrize("config", [{}, {"reference": {"kind": "curriculum"}, "randomisation": {"enabled": True}},
                                    {"normalisation": {"enabled": True}}])
def test_env_passes_gymnasium_and_sb3_checkers(controller, config) -> None:
    env = SoftArmTriggerEnv(config, controller=controller)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a checker's warning is a failure
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env, warn=True)


def test_registered_id_builds_the_env(controller) -> None:
    env = gym.make(ENV_ID, config={"rho": 1.0, "episode_steps": 30}, controller=controller)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6,) and obs.dtype == np.float32
    assert env.unwrapped.config.rho == 1.0
    assert len(rollout(env.unwrapped, lambda o: 1, seed=0)[0]) == 30


def test_forced_solves_are_paid_for_in_the_reward(controller) -> None:
    rho = 0.7
    env = SoftArmTriggerEnv({"rho": rho}, controller=controller)
    rewards, infos, observations = rollout(env, lambda o: 0, seed=1)
    horizon = controller.model.config.horizon
    solved = np.array([i["solved"] for i in infos])
    # Never proposed: the supervisor solves at the start and after N - 1 = 24 reuses.
    np.testing.assert_array_equal(np.flatnonzero(solved), np.arange(0, 200, horizon))
    assert all(i["forced"] == i["solved"] for i in infos)
    assert [i["reason"] for i in infos][:2] == ["empty", "skip"] and infos[horizon]["reason"] == "horizon"
    for reward, info, obs in zip(rewards, infos, observations[1:], strict=True):
        tracking = REWARD_WEIGHT * float(obs[:3].astype(float) @ obs[:3].astype(float))
        assert reward + tracking == pytest.approx(-rho * info["solved"], abs=1e-4)
    stats = infos[-1]["episode_stats"]
    assert stats["trigger_rate"] == pytest.approx(8 / 200) and stats["proposed_rate"] == 0.0


def test_failed_solve_forces_the_next_step_and_is_paid_for(controller) -> None:
    calls = {"n": 0}

    def flaky(u_ini, y_ini, ref):
        calls["n"] += 1
        if calls["n"] == 2:
            raise SolverError("injected failure")
        return controller.solver.solve(u_ini, y_ini, ref)

    env = SoftArmTriggerEnv({"rho": 1.0, "episode_steps": 6}, controller=controller, solve=flaky)
    actions = iter([1, 1, 0, 0, 0, 0])
    rewards, infos, observations = rollout(env, lambda o: next(actions), seed=0)
    assert infos[1]["solve_failed"] and infos[2]["reason"] == "failed" and infos[2]["forced"]
    assert infos[2]["solved"] and not infos[3]["solved"]
    tracking = REWARD_WEIGHT * float(observations[3][:3].astype(float) @ observations[3][:3].astype(float))
    assert rewards[2] == pytest.approx(-(tracking + 1.0), rel=1e-5)


def test_env_episode_equals_the_core_closed_loop(controller) -> None:
    """The env composes the core: same plant seed and policy -> the same episode as run_episode."""
    threshold = ThresholdPolicy(0.235)
    env = SoftArmTriggerEnv({"rho": 0.5}, controller=controller)
    rewards, infos, _ = rollout(env, lambda o: int(threshold.propose(o.astype(float))),
                                seed=0, options={"plant_seed": 3})
    core = episode(controller, threshold, circle(ArmParams()), seed=3, rho=0.5)
    assert [i["solved"] for i in infos] == core.solved
    np.testing.assert_allclose(rewards, core.rewards, rtol=1e-9, atol=1e-9)


def test_seeded_resets_are_reproducible_and_seeds_differ(controller) -> None:
    env = SoftArmTriggerEnv({"reference": {"kind": "curriculum"}, "randomisation": {"enabled": True}},
                            controller=controller)
    first = rollout(env, lambda o: int(o[0] > 0), seed=5)
    ref_first, effects_first = env.reference.copy(), env.arm.effects
    again = rollout(env, lambda o: int(o[0] > 0), seed=5)
    np.testing.assert_array_equal(env.reference, ref_first)
    assert env.arm.effects == effects_first
    assert first[0] == again[0]
    rollout(env, lambda o: 1, seed=6)
    assert not np.array_equal(env.reference, ref_first)


def test_randomisation_draws_within_ranges() -> None:
    rng = np.random.default_rng(0)
    assert sample_effects(rng, RandomisationConfig()) == NonIdealEffects()
    config = RandomisationConfig(enabled=True, effect_probability=1.0, latency_samples=(0, 2))
    for _ in range(20):
        effects = sample_effects(rng, config)
        assert effects.active
        assert config.lag_time_constant_s[0] <= effects.lag_time_constant_s <= config.lag_time_constant_s[1]
        assert config.backlash_steps[0] <= effects.backlash_steps <= config.backlash_steps[1]
        assert 0 <= effects.latency_samples <= 2
        offset = np.hypot(*effects.payload_offset_mm[:2])
        assert config.payload_offset_mm[0] - 1e-9 <= offset <= config.payload_offset_mm[1] + 1e-9


def test_normalisation_scales_reward_to_the_periodic_cost(controller) -> None:
    env = SoftArmTriggerEnv({"normalisation": {"enabled": True}}, controller=controller)
    rewards, infos, observations = rollout(env, lambda o: 1, seed=2)
    assert env.observation_space.high[0] == 10.0
    assert all(np.all(np.abs(o) <= 10.0) for o in observations)
    # Periodic DeePC in its own domain: the scaled tracking cost per step is about 1 by construction.
    tracking = -np.array(rewards[-144:]) - 0.5
    assert 0.6 < tracking.mean() < 1.6
    stats = infos[-1]["episode_stats"]
    solves = 200 * stats["trigger_rate"]
    raw_tracking = -(stats["raw_return"] + 0.5 * solves)
    assert stats["return"] == pytest.approx(-(raw_tracking / env.scales.stage_cost + 0.5 * solves))


@pytest.mark.parametrize("config, field", [({"rho": 0}, "rho"), ({"rho": -1.0}, "rho"), ({"reward": 1}, "reward"),
                                           ({"reference": {"kind": "spiral"}}, "reference.kind")])
def test_bad_env_config_names_the_field(controller, config, field) -> None:
    with pytest.raises(InputError, match=field):
        SoftArmTriggerEnv(config, controller=controller)


def test_an_arm_whose_actuator_cannot_reach_the_input_bounds_is_refused(controller) -> None:
    params = ArmParams()
    short = params.model_copy(update={"actuator": params.actuator.model_copy(update={"max_abs_steps": 1000})})
    with pytest.raises(InputError, match="u_min_steps: -1200 is beyond the actuator range"):
        SoftArmTriggerEnv(controller=controller, params=short)


@pytest.mark.parametrize("action", [2, -1, "0", 0.4, None, np.array([0, 1]), 1.0])
def test_actions_outside_the_action_space_are_refused(controller, action) -> None:
    env = SoftArmTriggerEnv(controller=controller)
    env.reset(seed=0)
    with pytest.raises(InputError, match="action"):
        env.step(action)
    assert env.t == 0  # nothing stepped


@pytest.mark.parametrize("action, solve", [(True, True), (np.int64(0), False), (np.array(1), True),
                                           (np.array([1]), True), (np.bool_(False), False)])
def test_integer_and_bool_actions_are_taken(controller, action, solve) -> None:
    env = SoftArmTriggerEnv(controller=controller)
    env.reset(seed=0)
    env.step(1)  # fills the buffer, so a 0 is not overridden
    assert env.step(action)[4]["proposed"] is solve


def test_stepping_outside_an_episode_needs_a_reset(controller) -> None:
    env = SoftArmTriggerEnv({"episode_steps": 3}, controller=controller)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(1)
    with pytest.raises(gym.error.ResetNeeded):
        env.episode_stats()
    env.reset(seed=0)
    for _ in range(3):
        env.step(1)
    error, stats = env.loop.error.copy(), env.episode_stats()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(1)
    np.testing.assert_array_equal(env.loop.error, error)
    assert env.episode_stats() == stats
    env.reset(seed=0)
    env.step(1)


@pytest.mark.parametrize("options, field", [
    ({"refrence": None}, "options.refrence"),
    ({"reference": np.zeros((50, 3))}, "options.reference"),
    ({"reference": np.zeros((200, 2))}, "options.reference"),
    ({"reference": np.zeros(600)}, "options.reference"),
    ({"reference": np.tile([500.0, 500.0, 500.0], (200, 1))}, "options.reference row 0"),
    ({"reference": np.full((200, 3), np.nan)}, "options.reference"),
    ({"plant_seed": -1}, "options.plant_seed"),
    ({"plant_seed": 1.5}, "options.plant_seed"),
    ({"effects": {"dropout_prob": 0.1}}, "options.effects"),
])
def test_bad_reset_options_name_the_option(controller, options, field) -> None:
    with pytest.raises(InputError, match=field):
        SoftArmTriggerEnv(controller=controller).reset(seed=0, options=options)


def test_a_reset_refused_leaves_no_episode_to_step(controller) -> None:
    env = SoftArmTriggerEnv(controller=controller)
    env.reset(seed=0)
    env.step(1)
    before = env.reference.copy()
    with pytest.raises(InputError, match="plant_seed"):
        env.reset(options={"reference": circle(ArmParams(), 200)[::-1].copy(), "plant_seed": -1})
    np.testing.assert_array_equal(env.reference, before)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(1)


def test_pinned_reference_is_tracked(controller) -> None:
    """The pinned reference is the one the errors are measured against: the same start pose (same
    plant seed) read against the circle and its reverse gives errors that differ by r_0 - r'_0."""
    reference = circle(ArmParams())
    env = SoftArmTriggerEnv(controller=controller)
    forward, _ = env.reset(seed=0, options={"reference": reference.tolist(), "plant_seed": np.int64(2)})
    np.testing.assert_array_equal(env.reference, reference)
    backward, _ = env.reset(seed=0, options={"reference": reference[::-1].copy(), "plant_seed": np.int64(2)})
    np.testing.assert_allclose(forward[:3] - backward[:3], reference[0] - reference[-1], atol=1e-4)


def test_episode_stats_rmse_so_far_is_over_the_steps_taken(controller) -> None:
    env = SoftArmTriggerEnv(controller=controller)
    env.reset(seed=0)
    errors = []
    for _ in range(100):
        env.step(1)
        errors.append(env.loop.error.copy())
    squares = [float(e @ e) for e in errors]
    assert env.episode_stats()["rmse_mm"] == math.sqrt(sum(squares) / len(squares))  # summed in step order, exactly


def test_the_tracking_term_uses_the_configured_weight(controller) -> None:
    weight, rho = 6.66, 0.7
    env = SoftArmTriggerEnv({"rho": rho, "weight": weight, "episode_steps": 30}, controller=controller)
    rewards, infos, observations = rollout(env, lambda o: 0, seed=0)
    for reward, info, obs in zip(rewards, infos, observations[1:], strict=True):
        e = obs[:3].astype(float)
        assert reward == pytest.approx(-(weight * float(e @ e) + rho * info["solved"]), rel=1e-5, abs=1e-4)


@pytest.mark.parametrize("effects", [NonIdealEffects(), NonIdealEffects(lag_time_constant_s=0.1, backlash_steps=12.0)])
def test_scaled_errors_and_costs_are_unit_sized_in_the_calibration_episode(controller, effects) -> None:
    """Periodic DeePC on the calibration circle, in the episode's own domain, is what the scales measure:
    there e / sigma_e and de / sigma_de have unit RMS per component, and the scaled stage cost a unit mean."""
    from shared.arm.twin import SimArm
    from shared.episode import run_episode
    from shared.rl.curriculum import calibration_reference
    from shared.rl.normalisation import CALIBRATION_SEED
    from shared.trigger.policies import PeriodicPolicy

    env = SoftArmTriggerEnv({"rho": 0.5, "normalisation": {"enabled": True}}, controller=controller)
    reference = calibration_reference(env.params, 200)
    rewards, infos, observations = rollout(env, lambda o: 1, seed=0, options={
        "reference": reference, "plant_seed": CALIBRATION_SEED, "effects": effects})
    assert all(i["solved"] for i in infos)
    window = np.array(observations[1:], dtype=float)[-144:]
    assert np.sqrt(np.mean(window[:, :3] ** 2)) == pytest.approx(1.0, rel=1e-4)
    assert np.sqrt(np.mean(window[:, 3:] ** 2)) == pytest.approx(1.0, rel=1e-4)
    assert np.mean(-np.array(rewards[-144:]) - 0.5) == pytest.approx(1.0, rel=1e-4)
    core = run_episode(SimArm(env.params, effects, seed=CALIBRATION_SEED), controller.loop(), PeriodicPolicy(),
                       reference, rho=0.5, seed=CALIBRATION_SEED)
    np.testing.assert_allclose(env.episode_stats()["raw_return"], sum(core.rewards), rtol=1e-9)
    if effects.active:  # calibrated in that domain: not the nominal twin's scales
        assert env.scales != env.nominal_scales()


def test_forced_solves_are_paid_for_in_the_normalised_reward(small_controller):
    """With normalisation on, the price of a solve is still paid on delta_t after the override."""
    rho = 0.7
    env = SoftArmTriggerEnv({"rho": rho, "normalisation": {"enabled": True}, "episode_steps": 20},
                            controller=small_controller)
    env.reset(seed=1)
    solved = []
    for _ in range(20):
        _, reward, _, _, info = env.step(0)  # never proposes: every solve is the supervisor's
        e = env.loop.error
        solved.append(info["solved"])
        assert reward == pytest.approx(-(env.config.weight * float(e @ e) / env.scales.stage_cost
                                         + rho * info["solved"]), rel=1e-9)
    assert sum(solved) == 3  # t = 0, 8, 16 (N = 8)


def test_a_proposal_at_a_forced_step_still_counts_as_forced(small_controller):
    env = SoftArmTriggerEnv({"rho": 1.0, "episode_steps": 20}, controller=small_controller)
    env.reset(seed=0)
    first = env.step(1)[4]  # the policy asks, but the buffer is empty anyway
    assert first["reason"] == "empty" and first["forced"]
    for _ in range(7):  # t = 1 .. 7: the N - 1 = 7 buffered inputs
        env.step(0)
    at_horizon = env.step(1)[4]  # t = 8: the plan is used up, and the policy asks too
    assert at_horizon["reason"] == "horizon" and at_horizon["forced"]
