"""Separate actor and critic learning rates for SB3's PPO and A2C (as the reference implementation trains them).

SB3 puts all policy parameters in one optimizer and, at every update, ``_update_learning_rate``
overwrites the rate of every parameter group with the single ``learning_rate`` schedule. Here
the policy builds one Adam with two named groups (actor: 1e-3, critic: 1e-2 by default) and the
algorithms re-apply each group's own rate instead. The rates are constructor arguments of the
policy, so they are saved in the policy file and survive ``save``/``load``.

With disjoint parameter sets one optimizer over two groups equals the reference's two
optimizers. A gradient-norm clip, when asked for per group (``group_max_grad_norm``, A2C), is
applied to each network's own gradient as the reference's two optimizers do: SB3 clips the joint
norm, where the critic's much larger gradient would shrink the actor's step to nothing.

The policy also replaces SB3's rollout ``forward`` for its binary action: SB3 builds a torch
``Categorical`` (with argument validation) at every environment step, which cost as much as the
environment itself; a log-softmax, one multinomial draw and a gather give the same actions,
values and log-probabilities at a fraction of the cost. Updates still go through SB3's
``evaluate_actions``.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import Schedule


class GroupClippedAdam(th.optim.Adam):
    """Adam that first clips each parameter group's gradient to the group's ``max_grad_norm`` (if set)."""

    def step(self, closure=None):  # torch's signature
        for group in self.param_groups:
            limit = group.get("max_grad_norm")
            if limit is not None:
                th.nn.utils.clip_grad_norm_(group["params"], limit)
        return super().step(closure)


class SplitRatePolicy(ActorCriticPolicy):
    """Actor-critic policy whose optimizer has an ``actor`` and a ``critic`` parameter group.

    Args:
        actor_lr: learning rate of the policy network and its softmax head.
        critic_lr: learning rate of the value network and its head.
        fast_rollout: use the lean rollout ``forward`` (same law as SB3's; False: SB3's own).
        group_max_grad_norm: clip each network's gradient norm to this (Adam only); None = no clip.
        *args, **kwargs: as :class:`ActorCriticPolicy`.
    """

    def __init__(self, *args: Any, actor_lr: float = 1e-3, critic_lr: float = 1e-2, fast_rollout: bool = True,
                 group_max_grad_norm: float | None = None, **kwargs: Any) -> None:
        self._rates = {"actor": float(actor_lr), "critic": float(critic_lr)}
        self.fast_rollout = fast_rollout
        self.group_max_grad_norm = group_max_grad_norm
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        if not isinstance(self.action_space, spaces.Discrete):
            raise ValueError(f"SplitRatePolicy is for discrete actions, got {self.action_space}")
        super()._build(lr_schedule)
        critic = [*self.mlp_extractor.value_net.parameters(), *self.value_net.parameters()]
        if not self.share_features_extractor:
            critic += list(self.vf_features_extractor.parameters())
        critic_ids = {id(p) for p in critic}
        actor = [p for p in self.parameters() if id(p) not in critic_ids]
        groups = [{"params": actor, "lr": self._rates["actor"], "name": "actor"},
                  {"params": critic, "lr": self._rates["critic"], "name": "critic"}]
        optimizer_class = self.optimizer_class
        if self.group_max_grad_norm is not None:
            if optimizer_class is not th.optim.Adam:
                raise ValueError("group_max_grad_norm needs the Adam optimizer")
            optimizer_class = GroupClippedAdam
            for group in groups:
                group["max_grad_norm"] = self.group_max_grad_norm
        self.optimizer = optimizer_class(groups, lr=self._rates["actor"], **self.optimizer_kwargs)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """(actions (n,), values (n, 1), log pi(action) (n,)) for a batch of observations (n, 6)."""
        if not self.fast_rollout:
            return super().forward(obs, deterministic)
        features = self.extract_features(obs)
        if self.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
        else:
            latent_pi = self.mlp_extractor.forward_actor(features[0])
            latent_vf = self.mlp_extractor.forward_critic(features[1])
        log_p = th.log_softmax(self.action_net(latent_pi), dim=-1)
        actions = th.argmax(log_p, dim=-1) if deterministic else th.multinomial(log_p.exp(), 1).squeeze(-1)
        return actions, self.value_net(latent_vf), log_p.gather(-1, actions.unsqueeze(-1)).squeeze(-1)

    @property
    def group_rates(self) -> dict[str, float]:
        """Learning rate of each named parameter group."""
        return dict(self._rates)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(actor_lr=self._rates["actor"], critic_lr=self._rates["critic"], fast_rollout=self.fast_rollout,
                    group_max_grad_norm=self.group_max_grad_norm)
        return data


class _SplitRateMixin:
    """Re-apply each parameter group's own rate where SB3 would overwrite them all."""

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        rates = self.policy.group_rates  # type: ignore[attr-defined]
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            for group in optimizer.param_groups:
                group["lr"] = rates[group["name"]]
        self.logger.record("train/actor_lr", rates["actor"])  # type: ignore[attr-defined]
        self.logger.record("train/critic_lr", rates["critic"])  # type: ignore[attr-defined]


class SplitRatePPO(_SplitRateMixin, PPO):
    """SB3 PPO with separate actor/critic learning rates (use with :class:`SplitRatePolicy`)."""


class SplitRateA2C(_SplitRateMixin, A2C):
    """SB3 A2C with separate actor/critic learning rates (use with :class:`SplitRatePolicy`)."""
