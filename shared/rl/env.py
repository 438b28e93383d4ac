"""``SoftArmTrigger-v0``: the event-triggered DeePC loop as a Gymnasium environment.

The environment composes the core's pieces and copies none of their logic: the twin
(:class:`shared.arm.twin.SimArm`), the SVD-DeePC solver and the supervisor of eq. (8) inside
:class:`shared.trigger.loop.EventTriggeredLoop`. One step is one sample of Algorithm 1:

* observation s_t = [e_{t-1}, de_{t-1}] (6,), the error e = r - y in mm of the last sample and its
  change (as the reference implementation; scaled when normalisation is on), de = 0 at reset (the
  timing of :mod:`shared.trigger.loop`);
* action a_t in {0, 1}: propose a re-solve;
* reward R_t = -(||e_t||^2_W + rho delta_t) with e_t = r_t - y_t of the sample that this step's
  command produced (the next observation's error, so the action weighs on it), W = weight I
  (3.33 I by default) and delta_t the action **after** the override, so forced solves (empty
  buffer, N - 1 reuses, failed solve) are paid for;
* episodes of ``episode_steps`` (200) samples end by truncation only.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.controller import Controller, default_controller
from shared.errors import InputError
from shared.metrics import RMSE_WINDOW, stage_reward
from shared.references import check_workspace
from shared.rl.config import EnvConfig, validated
from shared.rl.curriculum import sample_reference
from shared.rl.normalisation import Scales, calibrate
from shared.rl.randomisation import sample_effects
from shared.trigger.loop import EventTriggeredLoop, SolveFn, StepOutcome
from shared.trigger.supervisor import Reason
from shared.validate import finite_array

RAW_BOUND_MM = 1000.0  # |e| and |de| cannot exceed the workspace size (~200 mm); a safe box
FORCED = frozenset({Reason.EMPTY, Reason.HORIZON, Reason.FAILED})
RESET_OPTIONS = frozenset({"reference", "plant_seed", "effects"})


def proposal(action: object) -> bool:
    """a_t of one step as a bool: 0 or 1 as a Python or NumPy integer or bool, or a one-element
    integer array (what vectorised envs hand on); anything else is an :class:`InputError`."""
    value = np.asarray(action)
    if value.size == 1 and (value.dtype == bool or np.issubdtype(value.dtype, np.integer)) and value.item() in (0, 1):
        return bool(value.item())
    raise InputError("action", f"must be 0 or 1 (Discrete(2)), got {action!r}")


class SoftArmTriggerEnv(gym.Env[np.ndarray, np.int64]):
    """Learn *when* to re-solve DeePC (paper §III-C). See the module docstring.

    Args:
        config: :class:`EnvConfig` or a dict of its fields (rho, reference, randomisation, ...).
        controller: the DeePC stack; default: the paper's, built once per process.
        solve: replaces the in-process solver call (same signature as ``Solver.solve``).
        params: arm constants of the twin.

    ``reset(options=...)`` accepts ``reference`` ((episode_steps, 3) mm, inside the workspace),
    ``plant_seed`` (int >= 0) and ``effects`` (:class:`NonIdealEffects`) to pin an episode, e.g. for
    evaluation; other keys, and bad values, are an :class:`InputError` naming the option.
    Stepping before :meth:`reset` or after truncation raises gymnasium's ``ResetNeeded``.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | dict | None = None, controller: Controller | None = None,
                 solve: SolveFn | None = None, params: ArmParams | None = None) -> None:
        super().__init__()
        self.config = validated(EnvConfig, config or {})
        self.params = params or ArmParams()
        self.controller = controller or default_controller()
        self.controller.model.config.check_actuator_range(self.params.actuator.max_abs_steps)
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
        self._stats: dict[str, float] | None = None  # None until the first reset
        self._sq_errors: list[float] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode at the straight pose; draws reference, domain and noise seed from ``np_random``."""
        super().reset(seed=seed)
        self._stats = None  # no episode until this reset has passed its checks
        options = options or {}
        if unknown := sorted(set(options) - RESET_OPTIONS):
            raise InputError(f"options.{unknown[0]}", f"unknown reset option; use {', '.join(sorted(RESET_OPTIONS))}")
        steps = self.config.episode_steps
        reference = options.get("reference")
        if reference is None:
            reference = sample_reference(self.np_random, self.config.reference, self.params, steps)
        else:
            reference = check_workspace(finite_array(reference, "options.reference", (steps, 3)), self.params,
                                        "options.reference")
        effects = options.get("effects")
        if effects is None:
            effects = sample_effects(self.np_random, self.config.randomisation)
        elif not isinstance(effects, NonIdealEffects):
            raise InputError("options.effects", f"must be a NonIdealEffects, got {type(effects).__name__}")
        plant_seed = options.get("plant_seed")
        if plant_seed is None:
            plant_seed = int(self.np_random.integers(2**31 - 1))
        elif isinstance(plant_seed, bool) or not isinstance(plant_seed, int | np.integer) or plant_seed < 0:
            raise InputError("options.plant_seed", f"must be an integer >= 0, got {plant_seed!r}")
        self.reference = np.asarray(reference, dtype=float)
        self.arm.effects = effects
        start = self.arm.reset(int(plant_seed))
        self.scales = self._scales(effects)
        self.t = 0
        self._stats = {"return": 0.0, "raw_return": 0.0, "solves": 0, "forced": 0, "proposed": 0, "failures": 0}
        self._sq_errors = []
        raw = self.loop.reset(start.tip_mm, self.reference[0])
        return self._observation(raw), {"plant_seed": int(plant_seed), "randomised": effects.active}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One sample: decide (policy + override), apply u_t, measure y_t, pay the reward."""
        if self._stats is None or self.t >= self.config.episode_steps:
            raise ResetNeeded("the episode is over (or never started): call reset() before step()")
        proposed = proposal(action)
        outcome = self.loop.step(self.reference, self.t, proposed)
        measurement = self.arm.step(outcome.command)
        raw = self.loop.observe(measurement.tip_mm, self.reference[self.t])
        solved = outcome.decision.solve
        error = raw[:3]
        raw_reward = stage_reward(error, solved, self.config.rho, self.config.weight)
        reward = raw_reward if self.scales is None else \
            stage_reward(error, solved, self.config.rho, self.config.weight, self.scales.stage_cost)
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
        """Totals of the episode so far: returns (scaled and raw), trigger rate, and the RMSE (mm) over
        its last :data:`shared.metrics.RMSE_WINDOW` steps (all of them while there are fewer).

        The RMSE is :func:`shared.metrics.rmse_mm`'s, from the squared errors kept step by step (an
        environment keeps no trajectory); summed in step order, it may differ from that function's
        pairwise sum in the last bits, and the committed training curves were written so."""
        if self._stats is None:
            raise ResetNeeded("no episode yet: call reset() first")
        stats = self._stats
        steps = max(self.t, 1)
        tail = self._sq_errors[-RMSE_WINDOW:]
        return {"return": stats["return"], "raw_return": stats["raw_return"], "steps": self.t,
                "trigger_rate": stats["solves"] / steps, "forced_rate": stats["forced"] / steps,
                "proposed_rate": stats["proposed"] / steps, "solve_failures": stats["failures"],
                "rmse_mm": math.sqrt(sum(tail) / len(tail)) if tail else 0.0}  # summed in step order

    def _record(self, reward: float, raw_reward: float, solved: bool, forced: bool, proposed: bool,
                failed: bool, error: np.ndarray) -> None:
        stats = self._stats
        stats["return"] += reward
        stats["raw_return"] += raw_reward
        stats["solves"] += solved
        stats["forced"] += forced
        stats["proposed"] += proposed
        stats["failures"] += failed
        self._sq_errors.append(float(error @ error))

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
