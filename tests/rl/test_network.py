"""The numpy decision head gives the actions torch gives, and hands near ties to torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th

from shared.rl.agents import hyperparameters, make_model
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.network import dense_net
from shared.rl.policy_io import NetworkActor, decision_head, load_model

COMMITTED = Path(__file__).resolve().parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"


@pytest.fixture(scope="module", params=["committed_ppo", "dqn", "a2c"])
def model(request, small_controller):
    if request.param == "committed_ppo":
        return load_model(COMMITTED)[0]
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    return make_model(env, hyperparameters(request.param), seed=5)


def _observations(n=3000):
    return np.random.default_rng(1).normal(0.0, 0.4, size=(n, 6))


def _torch_outputs(policy, obs: np.ndarray) -> np.ndarray:
    tensor = th.as_tensor(obs, dtype=th.float32)
    with th.no_grad():
        if hasattr(policy, "q_net"):
            return policy.q_net(tensor).double().numpy()
        return policy.action_net(policy.mlp_extractor.forward_actor(
            policy.extract_features(tensor, policy.pi_features_extractor))).double().numpy()


def test_head_matches_torch_within_its_rounding_bound(model):
    head = decision_head(model.policy)
    obs = _observations()
    torch_z = _torch_outputs(model.policy, obs)
    for o, tz in zip(obs, torch_z, strict=True):
        z, bound = head.forward(o)
        assert np.all(np.abs(z - tz) <= bound) and np.all(bound < 1e-3 * (1 + np.abs(z)))


def test_greedy_actions_equal_torchs(model):
    actor = NetworkActor(model)
    obs = _observations()
    with th.no_grad():
        expected = [int(model.policy._predict(th.as_tensor(o, dtype=th.float32).reshape(1, -1),
                                              deterministic=True)[0]) for o in obs]
    assert [actor.act(o) for o in obs] == expected
    assert 0 < sum(expected) < len(expected) and actor.torch_calls < len(obs) // 50


def test_a_near_tie_is_decided_by_torch(model):
    actor = NetworkActor(model)
    obs = _observations()
    actions = np.array([actor.act(o) for o in obs])
    low, high = obs[actions == 0][0], obs[actions == 1][0]
    for _ in range(60):  # bisect the segment down to the decision boundary
        mid = (low + high) / 2
        (high if actor.act(mid) else low)[:] = mid
    before = actor.torch_calls
    assert actor.act(high) == 1 and actor.act(low) == 0
    assert actor.torch_calls == before + 2  # both ends lie within rounding of the tie


def test_sampled_actions_equal_torchs_draws(small_controller):
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    a2c = make_model(env, hyperparameters("a2c"), seed=3)
    fast, slow = NetworkActor(a2c, temperature=0.5), NetworkActor(a2c, temperature=0.5)
    slow.head = None  # torch for every draw
    obs = _observations(1000)
    fast.reseed(11)
    slow.reseed(11)
    assert [fast.act(o) for o in obs] == [slow.act(o) for o in obs]
    assert slow.torch_calls == len(obs) and fast.torch_calls < 10


def test_unknown_layers_have_no_numpy_twin():
    assert dense_net(th.nn.Sequential(th.nn.Linear(6, 4), th.nn.LayerNorm(4))) is None
    assert dense_net(th.nn.Sequential(th.nn.Linear(6, 4), th.nn.ReLU(), th.nn.ReLU())) is None
    th.manual_seed(0)
    modules = (th.nn.Flatten(), th.nn.Sequential(th.nn.Linear(6, 4), th.nn.Tanh()), th.nn.Linear(4, 2))
    net, obs = dense_net(*modules), _observations(50)
    with th.no_grad():
        expected = th.nn.Sequential(*modules)(th.as_tensor(obs, dtype=th.float32)).double().numpy()
    for o, tz in zip(obs, expected, strict=True):
        z, bound = net.forward(o)
        assert np.all(np.abs(z - tz) <= bound)
