"""``SoftArmTrigger-v0``: the event-triggered DeePC loop as a Gymnasium environment.

The environment composes the core's pieces and copies none of their logic: the twin
(:class:`shared.arm.twin.SimArm`), the SVD-DeePC solver and the supervisor of eq. (8) inside
:class:`shared.trigger.loop.EventTriggeredLoop`. One step is one sample of Algorithm 1:

* observation s_t = [e_t, de_t] (6,), e = r - y in mm (reference-facts §6; scaled when
  normalisation is on), de = 0 at reset;
* action a_t in {0, 1}: propose a re-solve;
* reward R_t = -(||e_t||^2_W + rho delta_t) with W = 3.33 I and delta_t the action **after** the
  override, so forced solves (empty buffer, N - 1 reuses, failed solve) are paid for;
* episodes of ``episode_steps`` (200) samples end by truncation only.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.controller import Controller, build_controller, load_dataset
from shared.metrics import stage_reward
from shared.rl.config import EnvConfig, validated
from shared.rl.curriculum import sample_reference
from shared.rl.normalisation import Scales, calibrate
from shared.rl.randomisation import sample_effects
from shared.trigger.loop import EventTriggeredLoop, SolveFn, StepOutcome
from shared.trigger.supervisor import Reason

RAW_BOUND_MM = 1000.0  # |e| and |de| cannot exceed the workspace size (~200 mm); a safe box
FORCED = frozenset({Reason.EMPTY, Reason.HORIZON, Reason.FAILED})


def default_controller(data_seed: int = 0) -> Controller:
    """The paper's controller on a fresh ramp-and-hold data set, built once per process and seed."""
    return _controller(int(data_seed))


@functools.lru_cache(maxsize=4)
def _controller(data_seed: int) -> Controller:
    return build_controller(load_dataset(None, data_seed))


class SoftArmTriggerEnv(gym.Env[np.ndarray, np.int64]):
    """Learn *when* to re-solve DeePC (paper §III-C). See the module docstring.

    Args:
        config: :class:`EnvConfig` or a dict of its fields (rho, reference, randomisation, ...).
        controller: the DeePC stack; default: the paper's, built once per process.
        solve: replaces the in-process solver call (same signature as ``Solver.solve``).
        params: arm constants of the twin.

    ``reset(options=...)`` accepts ``reference`` ((steps, 3) mm), ``plant_seed`` (int) and
    ``effects`` (:class:`NonIdealEffects`) to pin an episode, e.g. for evaluation.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | dict | None = None, controller: Controller | None = None,
                 solve: SolveFn | None = None, params: ArmParams | None = None) -> None:
        super().__init__()
        self.config = validated(EnvConfig, config or {})
        self.params = params or ArmParams()
        self.controller = controller or default_controller()
        self.loop = EventTriggeredLoop(solve or self.controller.solver.solve, self.controller.model.config)
        self.arm = SimArm(self.params, seed=0)
        norm = self.config.normalisation
        bound = norm.clip if norm.enabled else RAW_BOUND_MM
        self.observation_space = spaces.Box(-bound, bound, shape=(6,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._nominal_scales: Scales | None = None
        self.scales: Scales | None = None
        self.reference = np.zeros((self.config.episode_steps, 3))
        self.t = 0
        self.last_outcome: StepOutcome | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode at the straight pose; draws reference, domain and noise seed from ``np_random``."""
        super().reset(seed=seed)
        options = options or {}
        steps = self.config.episode_steps
        reference = options.get("reference")
        if reference is None:
            reference = sample_reference(self.np_random, self.config.reference, self.params, steps)
        self.reference = np.asarray(reference, dtype=float)
        effects = options.get("effects")
        if effects is None:
            effects = sample_effects(self.np_random, self.config.randomisation)
        plant_seed = options.get("plant_seed")
        if plant_seed is None:
            plant_seed = int(self.np_random.integers(2**31 - 1))
        self.arm.effects = effects
        start = self.arm.reset(int(plant_seed))
        self.scales = self._scales(effects)
        self.t = 0
        self._stats = {"return": 0.0, "raw_return": 0.0, "solves": 0, "forced": 0, "proposed": 0,
                       "failures": 0, "sq_error_tail": 0.0}
        raw = self.loop.reset(start.tip_mm, self.reference[0])
        return self._observation(raw), {"plant_seed": int(plant_seed), "randomised": effects.active}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One sample: decide (policy + override), apply u_t, measure y_t, pay the reward."""
        proposed = bool(action)
        outcome = self.loop.step(self.reference, self.t, proposed)
        measurement = self.arm.step(outcome.command)
        raw = self.loop.observe(measurement.tip_mm, self.reference[self.t])
        solved = outcome.decision.solve
        error = raw[:3]
        raw_reward = stage_reward(error, solved, self.config.rho, self.config.weight)
        reward = raw_reward
        if self.scales is not None:
            reward = -(self.config.weight * float(error @ error) / self.scales.stage_cost + self.config.rho * solved)
        forced = solved and outcome.decision.reason in FORCED
        self.last_outcome = outcome
        self._record(reward, raw_reward, solved, forced, proposed, outcome.solve_error is not None, error)
        self.t += 1
        truncated = self.t >= self.config.episode_steps
        info = {"proposed": proposed, "solved": solved, "forced": forced, "reason": str(outcome.decision.reason),
                "solve_failed": outcome.solve_error is not None}
        if truncated:
            info["episode_stats"] = self.episode_stats()
        return self._observation(raw), float(reward), False, truncated, info

    def episode_stats(self) -> dict[str, float]:
        """Totals of the episode so far: returns (scaled and raw), trigger rate, RMSE over the last 144 steps."""
        stats = self._stats
        steps = max(self.t, 1)
        tail = min(steps, 144)
        return {"return": stats["return"], "raw_return": stats["raw_return"], "steps": self.t,
                "trigger_rate": stats["solves"] / steps, "forced_rate": stats["forced"] / steps,
                "proposed_rate": stats["proposed"] / steps, "solve_failures": stats["failures"],
                "rmse_mm": float(np.sqrt(stats["sq_error_tail"] / tail))}

    def _record(self, reward: float, raw_reward: float, solved: bool, forced: bool, proposed: bool,
                failed: bool, error: np.ndarray) -> None:
        stats = self._stats
        stats["return"] += reward
        stats["raw_return"] += raw_reward
        stats["solves"] += solved
        stats["forced"] += forced
        stats["proposed"] += proposed
        stats["failures"] += failed
        if self.t >= self.config.episode_steps - 144:
            stats["sq_error_tail"] += float(error @ error)

    def _observation(self, raw: np.ndarray) -> np.ndarray:
        if self.scales is None:
            return np.clip(raw, -RAW_BOUND_MM, RAW_BOUND_MM).astype(np.float32)
        return self.scales.observation(raw, self.config.normalisation.clip).astype(np.float32)

    def _scales(self, effects: NonIdealEffects) -> Scales | None:
        norm = self.config.normalisation
        if not norm.enabled:
            return None
        if norm.calibration == "per_domain" and effects.active:
            return calibrate(self.controller, self.config.weight, effects, self.params)
        if self._nominal_scales is None:
            self._nominal_scales = calibrate(self.controller, self.config.weight, None, self.params)
        return self._nominal_scales

    def nominal_scales(self) -> Scales | None:
        """Scales of the nominal twin (stored with a trained policy), None when normalisation is off."""
        return self._scales(NonIdealEffects()) if self.config.normalisation.enabled else None
