"""Test-time action sampling of A2C policies (the reference samples softmax(logits / 0.5))."""

from __future__ import annotations

import numpy as np
import pytest

from shared.errors import InputError
from shared.rl.agents import hyperparameters, make_model
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.policy_io import NetworkActor, learned


@pytest.fixture(scope="module")
def a2c(small_controller):
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    return make_model(env, hyperparameters("a2c"), seed=3)


def _observations(n=300):
    return np.random.default_rng(0).normal(0.0, 0.5, size=(n, 6))


def test_sampling_is_reproducible_per_episode_seed(a2c):
    policy = learned(a2c, {"eval_temperature": 0.5}, "a2c")
    obs = _observations()
    policy.reset(7)
    first = [policy.propose(o) for o in obs]
    policy.reset(7)
    again = [policy.propose(o) for o in obs]
    policy.reset(8)
    other = [policy.propose(o) for o in obs]
    assert first == again and first != other
    assert 0 < sum(first) < len(first)  # a fresh policy is near 50/50: sampling gives both actions


def test_sampled_rate_follows_the_tempered_softmax(small_controller):
    import torch as th

    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    model = make_model(env, hyperparameters("a2c"), seed=4)
    with th.no_grad():
        model.policy.action_net.bias.copy_(th.tensor([0.0, 0.8]))  # logits differ by ~0.8 at zero error
        logits = model.policy.action_net(model.policy.mlp_extractor.forward_actor(th.zeros(1, 6)))[0].numpy()

    def p_one(temperature: float) -> float:
        return float(1.0 / (1.0 + np.exp((logits[0] - logits[1]) / temperature)))

    assert p_one(0.5) - p_one(1.0) > 0.1  # the temperature matters at this state
    actor, obs = NetworkActor(model, temperature=0.5), np.zeros(6)
    rate = np.mean([actor.act(obs) for _ in range(4000)])
    assert rate == pytest.approx(p_one(0.5), abs=0.03)
    greedy = learned(model, {}, "a2c")
    assert all(greedy.propose(obs) == int(p_one(0.5) > 0.5) for _ in range(10))


def test_sampling_needs_a_positive_temperature(a2c):
    with pytest.raises(InputError, match="eval_temperature"):
        NetworkActor(a2c, temperature=0.0)
