"""Closed-loop episodes: plant + event-triggered loop + policy, and their metrics."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from shared.arm.params import ArmParams
from shared.arm.plant import Plant
from shared.arm.twin import SimArm
from shared.metrics import REWARD_WEIGHT, RMSE_WINDOW, rmse_mm, stage_reward
from shared.progress import progress
from shared.trigger.loop import EventTriggeredLoop, SolveFn, StepOutcome
from shared.trigger.policies import TriggerPolicy

if TYPE_CHECKING:
    from shared.controller import Controller


@dataclass
class EpisodeLog:
    """Per-step record of one episode (T steps)."""

    reference: np.ndarray
    y_mm: list[np.ndarray] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    proposed: list[bool] = field(default_factory=list)
    solved: list[bool] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    solve_time_s: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    failures: int = 0

    def append(self, y_mm: np.ndarray, command: np.ndarray, proposed: bool, solved: bool, reason: str,
               solve_time_s: float, reward: float, failed: bool) -> None:
        """Record one step: measurement y_t (3,) mm, command u_t (3,) steps, a_t, delta_t, why, the
        solve's wall time (s), R_t, and whether the solve failed."""
        self.y_mm.append(y_mm)
        self.commands.append(command)
        self.proposed.append(proposed)
        self.solved.append(solved)
        self.reasons.append(reason)
        self.solve_time_s.append(solve_time_s)
        self.rewards.append(reward)
        self.failures += failed

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as arrays, for saving and plotting."""
        steps = len(self.y_mm)
        return {
            "reference_mm": self.reference[:steps],
            "y_mm": np.array(self.y_mm),
            "command_steps": np.array(self.commands),
            "proposed": np.array(self.proposed),
            "solved": np.array(self.solved),
            "solve_time_s": np.array(self.solve_time_s),
            "reward": np.array(self.rewards),
        }

    def metrics(self) -> dict[str, float | int]:
        """The metrics of :mod:`shared.metrics` (RMSE over the last 144 steps and over all)."""
        y, r = np.array(self.y_mm), self.reference[: len(self.y_mm)]
        steps = len(y)
        return {
            "rmse_mm": rmse_mm(y, r, RMSE_WINDOW),
            "rmse_full_mm": rmse_mm(y, r, None),
            "trigger_rate": float(np.mean(self.solved)),
            "decision_time_s": float(np.sum(self.solve_time_s)),
            "return": float(np.sum(self.rewards)),
            "steps": steps,
            "solves": int(np.sum(self.solved)),
            "solve_failures": self.failures,
        }


def run_episode(plant: Plant, loop: EventTriggeredLoop, policy: TriggerPolicy, reference: np.ndarray,
                rho: float = 0.5, seed: int | None = 0, weight: float = REWARD_WEIGHT,
                show_progress: bool = False,
                on_step: Callable[[int, StepOutcome], None] | None = None) -> EpisodeLog:
    """Run one episode over ``reference`` (T, 3) mm; the reward uses ``rho`` and W = weight I.

    ``on_step(t, outcome)`` is called after the loop decided step t and before the plant applies
    the command (the distributed agent hands the decision to its publisher there, which sends it
    right after the command).
    """
    start = plant.reset(seed)
    policy.reset(seed)
    observation = loop.reset(start.tip_mm, reference[0])
    log = EpisodeLog(reference=reference)
    steps = range(len(reference))
    for t in progress(steps, desc=policy.name, unit="step") if show_progress else steps:
        proposed = policy.propose(observation)
        outcome = loop.step(reference, t, proposed)
        if on_step is not None:
            on_step(t, outcome)
        measurement = plant.step(outcome.command)
        observation = loop.observe(measurement.tip_mm, reference[t])
        solved = outcome.decision.solve
        log.append(measurement.tip_mm, outcome.command, proposed, solved, str(outcome.decision.reason),
                   outcome.solve_time_s, stage_reward(observation[:3], solved, rho, weight),
                   outcome.solve_error is not None)
    return log


def twin_episode(controller: Controller, policy: TriggerPolicy, reference: np.ndarray, seed: int, rho: float,
                 solve: SolveFn | None = None, params: ArmParams | None = None,
                 show_progress: bool = False, weight: float = REWARD_WEIGHT) -> EpisodeLog:
    """One closed-loop episode on the nominal twin with noise ``seed``; ``solve`` replaces the solver call,
    ``weight`` is W's (1/mm^2) in the reward."""
    params = params or ArmParams()
    controller.model.config.check_actuator_range(params.actuator.max_abs_steps)
    loop = controller.loop() if solve is None else EventTriggeredLoop(solve, controller.model.config)
    return run_episode(SimArm(params, seed=seed), loop, policy, reference, rho=rho, seed=seed,
                       weight=weight, show_progress=show_progress)
