"""SB3 agents: reference settings, separate actor/critic rates through learn() and save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm

from shared.errors import InputError
from shared.rl.agents import hyperparameters, make_model, quiet_logger
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.split_rate import SplitRateA2C, SplitRatePPO


def rates(model) -> dict[str, float]:
    return {group["name"]: group["lr"] for group in model.policy.optimizer.param_groups}


@pytest.fixture
def env(small_controller) -> SoftArmTriggerEnv:
    return SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)


@pytest.mark.parametrize("algo, cls", [("ppo", SplitRatePPO), ("a2c", SplitRateA2C)])
def test_actor_and_critic_rates_survive_learn_and_save_load(env, tmp_path, algo, cls) -> None:
    model = make_model(env, hyperparameters(algo), seed=0)
    assert rates(model) == {"actor": 1e-3, "critic": 1e-2}
    model.learn(400)  # two updates: SB3 would reset every group to one rate here
    assert rates(model) == {"actor": 1e-3, "critic": 1e-2}
    assert model.logger.name_to_value["train/critic_lr"] == 1e-2
    model.save(tmp_path / "model.zip")
    loaded = cls.load(tmp_path / "model.zip", env=env, device="cpu")
    assert rates(loaded) == {"actor": 1e-3, "critic": 1e-2}
    loaded.set_logger(quiet_logger())
    loaded.learn(200, reset_num_timesteps=False)
    assert rates(loaded) == {"actor": 1e-3, "critic": 1e-2}


def test_plain_sb3_would_overwrite_the_critic_rate(env) -> None:
    """Why the subclass exists: SB3's own rate update puts one rate in every group."""
    model = make_model(env, hyperparameters("ppo"), seed=0)
    model._setup_learn(10)
    BaseAlgorithm._update_learning_rate(model, model.policy.optimizer)
    assert rates(model) == {"actor": 1e-3, "critic": 1e-3}


def test_a2c_clips_actor_and_critic_gradients_separately(env) -> None:
    """A huge critic gradient must not shrink the actor's step (it would under SB3's joint clip)."""
    model = make_model(env, hyperparameters("a2c"), seed=0)
    optimizer = model.policy.optimizer
    actor, critic = (g["params"] for g in optimizer.param_groups)
    for p in actor:
        p.grad = th.full_like(p, 1e-4)
    for p in critic:
        p.grad = th.full_like(p, 1e3)
    actor_norm = th.linalg.vector_norm(th.cat([p.grad.ravel() for p in actor])).item()
    optimizer.step()
    assert th.linalg.vector_norm(th.cat([p.grad.ravel() for p in actor])).item() == pytest.approx(actor_norm)
    assert th.linalg.vector_norm(th.cat([p.grad.ravel() for p in critic])).item() == pytest.approx(0.5, rel=1e-4)
    loaded_kwargs = model.policy._get_constructor_parameters()
    assert loaded_kwargs["group_max_grad_norm"] == 0.5


def test_settings_follow_the_reference(env) -> None:
    ppo = make_model(env, hyperparameters("ppo"), seed=0)
    assert isinstance(ppo, PPO) and ppo.n_steps == 200 and ppo.batch_size == 200 and ppo.n_epochs == 10
    assert ppo.gamma == 0.98 and ppo.gae_lambda == 0.95 and ppo.clip_range(1.0) == 0.2 and ppo.ent_coef == 0.0
    assert not ppo.normalize_advantage
    assert ppo.policy.mlp_extractor.policy_net[0].out_features == 128
    assert ppo.policy.mlp_extractor.value_net[0].out_features == 128
    a2c = make_model(env, hyperparameters("a2c"), seed=0)
    assert isinstance(a2c, A2C) and a2c.ent_coef == 0.01 and a2c.normalize_advantage
    assert a2c.max_grad_norm == float("inf")  # SB3's joint clip is off: each network is clipped at 0.5
    assert isinstance(a2c.policy.optimizer, th.optim.Adam)
    assert [g["max_grad_norm"] for g in a2c.policy.optimizer.param_groups] == [0.5, 0.5]
    dqn = make_model(env, hyperparameters("dqn"), seed=0)
    assert isinstance(dqn, DQN) and dqn.learning_rate == 2e-3 and dqn.buffer_size == 5000
    assert dqn.learning_starts == 500 and dqn.batch_size == 64 and dqn.target_update_interval == 10
    assert dqn.exploration_schedule(1.0) == dqn.exploration_schedule(0.0) == 0.02
    assert dqn.q_net.q_net[0].out_features == 128


def test_unknown_algorithm_and_misspelt_setting_are_named() -> None:
    with pytest.raises(InputError, match="algo: unknown algorithm 'sac'"):
        hyperparameters("sac")
    with pytest.raises(InputError, match="hyper.gama"):
        hyperparameters("ppo", {"gama": 0.9})


def test_lean_rollout_forward_has_the_law_of_sb3s(env) -> None:
    import torch as th

    model = make_model(env, hyperparameters("ppo"), seed=0)
    model.learn(400)
    policy = model.policy
    obs = th.as_tensor(np.random.default_rng(0).normal(0, 0.5, (256, 6)), dtype=th.float32)
    with th.no_grad():
        actions, values, log_prob = policy(obs)
        distribution = policy.get_distribution(obs)
        np.testing.assert_allclose(log_prob, distribution.log_prob(actions), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(values, policy.predict_values(obs), rtol=1e-6)
        greedy, _, _ = policy(obs, deterministic=True)
        np.testing.assert_array_equal(greedy, distribution.get_actions(deterministic=True))
        policy.fast_rollout = False  # SB3's own forward: same greedy actions
        np.testing.assert_array_equal(policy(obs, deterministic=True)[0], greedy)


def test_learning_leaves_no_temporary_log_directory(env, tmp_path, monkeypatch) -> None:
    """SB3's default logger makes an empty ``SB3-<time>`` directory per ``learn()``; ours writes none."""
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    make_model(env, hyperparameters("ppo"), seed=0).learn(200)
    assert list(tmp_path.iterdir()) == []


def test_dqn_syncs_its_target_network_outright(env) -> None:
    """The reference copies the online network into the target every 10 updates (no Polyak averaging)."""
    dqn = make_model(env, hyperparameters("dqn"), seed=0)
    assert dqn.tau == 1.0 and dqn.gradient_steps == 1 and dqn.train_freq.frequency == 1


def test_overridden_settings_reach_the_sb3_model(env) -> None:
    ppo = make_model(env, hyperparameters("ppo", {"clip_range": 0.1, "n_epochs": 3, "n_steps": 100, "batch_size": 50,
                                                  "gae_lambda": 0.9, "ent_coef": 0.01, "gamma": 0.9, "hidden": 32,
                                                  "normalize_advantage": True, "max_grad_norm": 1.0,
                                                  "actor_lr": 3e-4, "critic_lr": 3e-3}), seed=0)
    assert ppo.clip_range(1.0) == 0.1 and ppo.n_epochs == 3 and ppo.n_steps == 100 and ppo.batch_size == 50
    assert ppo.gae_lambda == 0.9 and ppo.ent_coef == 0.01 and ppo.gamma == 0.9 and ppo.normalize_advantage
    assert ppo.max_grad_norm == 1.0 and ppo.policy.mlp_extractor.policy_net[0].out_features == 32
    assert rates(ppo) == {"actor": 3e-4, "critic": 3e-3}
    a2c = make_model(env, hyperparameters("a2c", {"n_steps": 100, "ent_coef": 0.0, "clip_per_network": False}), seed=0)
    assert a2c.n_steps == 100 and a2c.ent_coef == 0.0 and a2c.max_grad_norm == 0.5  # SB3's joint clip
    assert all("max_grad_norm" not in g for g in a2c.policy.optimizer.param_groups)
    rms = make_model(env, hyperparameters("a2c", {"optimizer": "rmsprop"}), seed=0)
    assert isinstance(rms.policy.optimizer, th.optim.RMSprop) and rates(rms) == {"actor": 1e-3, "critic": 1e-2}
    dqn = make_model(env, hyperparameters("dqn", {"learning_rate": 1e-3, "epsilon": 0.1, "buffer_size": 1000,
                                                  "learning_starts": 50, "batch_size": 32, "target_update_interval": 5,
                                                  "train_freq": 2, "max_grad_norm": 1.0}), seed=0)
    assert dqn.learning_rate == 1e-3 and dqn.exploration_schedule(0.5) == 0.1 and dqn.buffer_size == 1000
    assert dqn.learning_starts == 50 and dqn.batch_size == 32 and dqn.target_update_interval == 5
    assert dqn.train_freq.frequency == 2 and dqn.max_grad_norm == 1.0


@pytest.mark.parametrize("algo", ["ppo", "a2c"])
def test_the_rate_groups_split_the_policy_into_actor_and_critic(env, algo) -> None:
    """The value head learns at the critic's rate, the softmax head at the actor's; every parameter in one group."""
    policy = make_model(env, hyperparameters(algo), seed=0).policy
    groups = {g["name"]: {id(p) for p in g["params"]} for g in policy.optimizer.param_groups}
    critic = {id(p) for m in (policy.mlp_extractor.value_net, policy.value_net) for p in m.parameters()}
    actor = {id(p) for m in (policy.mlp_extractor.policy_net, policy.action_net) for p in m.parameters()}
    assert groups == {"actor": actor, "critic": critic}
    assert actor | critic == {id(p) for p in policy.parameters()}


def test_non_default_rates_survive_save_and_load(small_controller, tmp_path):
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    model = make_model(env, hyperparameters("ppo", {"actor_lr": 3e-4, "critic_lr": 3e-3}), seed=0)
    model.save(tmp_path / "m.zip")
    loaded = SplitRatePPO.load(tmp_path / "m.zip", env=env, device="cpu")
    loaded.set_logger(quiet_logger())
    loaded.learn(200, reset_num_timesteps=False)
    assert {g["name"]: g["lr"] for g in loaded.policy.optimizer.param_groups} == {"actor": 3e-4, "critic": 3e-3}
