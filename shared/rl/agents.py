"""DQN, A2C and PPO from stable-baselines3, configured as the reference implementation's agents (docs/rl.md).

Differences from the reference implementation that SB3 imposes or that we chose are listed in
``docs/rl.md``: DQN's Huber loss and gradient clip, DQN's uniform-random warm-up, PPO/A2C's
single optimizer with two rate groups, SB3's orthogonal initialisation and value bootstrapping
at truncation.
"""

from __future__ import annotations

import math
import sys
from typing import Literal

import torch as th
from pydantic import BaseModel, ConfigDict, Field
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import HumanOutputFormat, Logger

from shared.errors import InputError
from shared.rl.config import ALGOS, Algo, check_algo, validated
from shared.rl.split_rate import SplitRateA2C, SplitRatePolicy, SplitRatePPO

__all__ = ["ALGOS", "ALGO_CLASSES", "HYPER", "A2CHyper", "Algo", "DQNHyper", "PPOHyper", "check_algo",
           "hyperparameters", "make_model"]



class _Hyper(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    hidden: int = Field(128, ge=1, le=4096, description="width of the one hidden layer (ReLU)")
    gamma: float = Field(0.98, gt=0, lt=1, description="discount factor")


class _ActorCriticHyper(_Hyper):
    actor_lr: float = Field(1e-3, gt=0, le=1, description="actor (softmax policy) learning rate")
    critic_lr: float = Field(1e-2, gt=0, le=1, description="critic learning rate")
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE lambda")
    n_steps: int = Field(200, ge=2, le=100_000, description="rollout length per update (one episode)")
    fast_rollout: bool = Field(True, description="lean rollout forward, same law as SB3's (speed only)")
    ortho_init: bool = Field(True, description="SB3's orthogonal init (False: PyTorch's default, as the reference)")


class PPOHyper(_ActorCriticHyper):
    """PPO: clip 0.2, GAE 0.95, 10 full-batch epochs per 200-step rollout, no entropy bonus."""

    clip_range: float = Field(0.2, gt=0, le=10, description="PPO ratio clip")
    n_epochs: int = Field(10, ge=1, le=1000, description="epochs per update")
    batch_size: int = Field(200, ge=2, le=100_000, description="minibatch size (= n_steps: full batch)")
    ent_coef: float = Field(0.0, ge=0, description="entropy bonus (none in the reference)")
    normalize_advantage: bool = Field(False, description="advantage normalisation (off in the reference)")
    max_grad_norm: float | None = Field(None, gt=0, description="gradient-norm clip; None = none (reference)")


class A2CHyper(_ActorCriticHyper):
    """A2C: same nets and rates as PPO, entropy 0.01, normalised advantages, clip 0.5, one update per episode."""

    ent_coef: float = Field(0.01, ge=0, description="entropy coefficient")
    normalize_advantage: bool = Field(True, description="advantage normalisation")
    max_grad_norm: float | None = Field(0.5, gt=0, description="gradient-norm clip")
    clip_per_network: bool = Field(
        True, description="clip actor and critic gradients separately, as the reference's two optimizers (Adam)"
    )
    optimizer: Literal["adam", "rmsprop"] = Field("adam", description="adam as the reference (SB3's default: rmsprop)")
    eval_temperature: float | None = Field(
        0.5, gt=0, description="test-time actions sampled from softmax(logits / T), as the reference's A2C test; "
        "None = greedy"
    )


class DQNHyper(_Hyper):
    """DQN: lr 2e-3, epsilon 0.02, replay 5000 (starts at 500), batch 64, target sync every 10 updates."""

    learning_rate: float = Field(2e-3, gt=0, le=1, description="Adam learning rate")
    epsilon: float = Field(0.02, ge=0, le=1, description="constant exploration rate (0 at test)")
    buffer_size: int = Field(5000, ge=1, le=10_000_000, description="replay capacity (transitions)")
    learning_starts: int = Field(500, ge=0, description="transitions before the first update")
    batch_size: int = Field(64, ge=1, le=100_000, description="minibatch size")
    target_update_interval: int = Field(10, ge=1, description="updates between target syncs (one update per step)")
    train_freq: int = Field(1, ge=1, description="env steps per update")
    max_grad_norm: float | None = Field(10.0, gt=0, description="gradient-norm clip (SB3 default; None = none)")


HYPER: dict[str, type[_Hyper]] = {"dqn": DQNHyper, "a2c": A2CHyper, "ppo": PPOHyper}
ALGO_CLASSES: dict[str, type[BaseAlgorithm]] = {"dqn": DQN, "a2c": SplitRateA2C, "ppo": SplitRatePPO}


def hyperparameters(algo: str, overrides: dict | None = None) -> _Hyper:
    """The reference implementation's settings of ``algo`` with ``overrides`` (field names checked)."""
    model = HYPER[check_algo(algo)]
    try:
        return validated(model, overrides or {})
    except InputError as exc:
        raise InputError(f"hyper.{exc.field}", exc.message) from None


def _clip(value: float | None) -> float:
    return math.inf if value is None else value


def make_model(env, hyper: _Hyper, seed: int, verbose: int = 0) -> BaseAlgorithm:
    """A fresh SB3 model on ``env`` (CPU) of the algorithm ``hyper`` belongs to (see :func:`hyperparameters`).

    Its logger writes to standard output when ``verbose`` and nowhere otherwise. SB3's own default
    logger would make an empty temporary directory at every ``learn()``.
    """
    model = _build(env, hyper, seed, verbose)
    model.set_logger(quiet_logger(verbose))
    return model


def quiet_logger(verbose: int = 0) -> Logger:
    """An SB3 logger that writes to standard output when ``verbose`` and makes no directory.

    Set it on a loaded model before training it further (``model.set_logger(quiet_logger())``).
    """
    return Logger(folder=None, output_formats=[HumanOutputFormat(sys.stdout)] if verbose else [])


def _build(env, hyper: _Hyper, seed: int, verbose: int) -> BaseAlgorithm:
    common = {"gamma": hyper.gamma, "seed": seed, "verbose": verbose, "device": "cpu"}
    if isinstance(hyper, DQNHyper):
        return DQN("MlpPolicy", env, learning_rate=hyper.learning_rate, buffer_size=hyper.buffer_size,
                   learning_starts=hyper.learning_starts, batch_size=hyper.batch_size, tau=1.0,
                   train_freq=hyper.train_freq, gradient_steps=1, target_update_interval=hyper.target_update_interval,
                   exploration_fraction=1.0, exploration_initial_eps=hyper.epsilon,
                   exploration_final_eps=hyper.epsilon, max_grad_norm=_clip(hyper.max_grad_norm),
                   policy_kwargs={"net_arch": [hyper.hidden], "activation_fn": th.nn.ReLU}, **common)
    policy_kwargs = {"net_arch": {"pi": [hyper.hidden], "vf": [hyper.hidden]}, "activation_fn": th.nn.ReLU,
                     "actor_lr": hyper.actor_lr, "critic_lr": hyper.critic_lr, "fast_rollout": hyper.fast_rollout,
                     "ortho_init": hyper.ortho_init}
    if isinstance(hyper, PPOHyper):
        return SplitRatePPO(SplitRatePolicy, env, learning_rate=hyper.actor_lr, n_steps=hyper.n_steps,
                            batch_size=hyper.batch_size, n_epochs=hyper.n_epochs, gae_lambda=hyper.gae_lambda,
                            clip_range=hyper.clip_range, ent_coef=hyper.ent_coef, vf_coef=1.0,
                            normalize_advantage=hyper.normalize_advantage, max_grad_norm=_clip(hyper.max_grad_norm),
                            policy_kwargs=policy_kwargs, **common)
    joint_clip = hyper.max_grad_norm
    if hyper.optimizer == "rmsprop":
        policy_kwargs |= {"optimizer_class": th.optim.RMSprop, "optimizer_kwargs": {"alpha": 0.99, "eps": 1e-5}}
    elif hyper.clip_per_network and hyper.max_grad_norm is not None:
        policy_kwargs |= {"group_max_grad_norm": hyper.max_grad_norm}
        joint_clip = None  # SB3's joint clip off: each network is clipped on its own
    return SplitRateA2C(SplitRatePolicy, env, learning_rate=hyper.actor_lr, n_steps=hyper.n_steps,
                        gae_lambda=hyper.gae_lambda, ent_coef=hyper.ent_coef, vf_coef=1.0,
                        normalize_advantage=hyper.normalize_advantage, max_grad_norm=_clip(joint_clip),
                        use_rms_prop=False, policy_kwargs=policy_kwargs, **common)
