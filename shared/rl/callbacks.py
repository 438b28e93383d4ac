"""SB3 callbacks of a training run: curve, progress, validation checkpoints and phase timing."""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback

CURVE_FIELDS = ("episode", "timesteps", "return", "raw_return", "trigger_rate", "forced_rate", "rmse_mm",
                "solve_failures", "val_score", "val_trigger_rate", "val_rmse_mm")


class CurveRecorder(BaseCallback):
    """Writes one CSV row per finished training episode (from the env's ``episode_stats``).

    ``validate`` (optional) is called at the end of every episode with (episode, timesteps,
    trained_timesteps) and returns validation columns to add to that row, or None.
    ``trained_timesteps`` are the steps collected before the current rollout began: the data the
    weights have had updates from. An episode ends inside a rollout, before that rollout's update
    (PPO and A2C: its own episode's), so they lag ``timesteps`` by up to a rollout.
    """

    def __init__(self, path: Path, validate: Callable[[int, int, int], dict | None] | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.validate = validate
        self.episodes = 0
        self.trained_timesteps = 0
        self.last: dict[str, Any] = {}

    def _on_training_start(self) -> None:
        self._handle = self.path.open("w", newline="")
        self._writer = csv.DictWriter(self._handle, fieldnames=CURVE_FIELDS, extrasaction="ignore")
        self._writer.writeheader()

    def _on_rollout_start(self) -> None:
        self.trained_timesteps = self.num_timesteps  # the updates after the last rollout are done

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            stats = info.get("episode_stats")
            if stats is None:
                continue
            self.episodes += 1
            row = {"episode": self.episodes, "timesteps": self.num_timesteps} | stats
            if self.validate is not None:
                row |= self.validate(self.episodes, self.num_timesteps, self.trained_timesteps) or {}
            self._writer.writerow(row)
            self._handle.flush()
            self.last = row
        return True

    def _on_training_end(self) -> None:
        self._handle.close()


class ProgressReporter(BaseCallback):
    """Calls ``on_progress(done, total)`` every ``every`` steps and at the end."""

    def __init__(self, on_progress: Callable[[int, int], None], total: int, every: int = 100) -> None:
        super().__init__()
        self.on_progress, self.total, self.every = on_progress, total, every

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self.on_progress(min(self.num_timesteps, self.total), self.total)
        return True

    def _on_training_end(self) -> None:
        self.on_progress(min(self.num_timesteps, self.total), self.total)


@dataclass
class Timings:
    """Where the wall time of a run went (s): env steps, rollout collection, updates, validation."""

    total_s: float = 0.0
    env_s: float = 0.0
    rollout_s: float = 0.0
    validation_s: float = 0.0
    final_validation_s: float = 0.0  # the part of validation_s after learn(), outside every rollout
    env_steps: int = 0
    extra: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, float]:
        """Seconds and shares; ``policy_and_sb3_s`` is rollout time outside the env (predict, buffers)."""
        rollout = self.rollout_s - (self.validation_s - self.final_validation_s)
        update = self.total_s - self.rollout_s - self.final_validation_s
        parts = {"env_s": self.env_s, "policy_and_sb3_s": rollout - self.env_s, "update_s": update,
                 "validation_s": self.validation_s}
        total = self.total_s or math.inf
        return {"total_s": self.total_s, **parts, **{f"{k[:-2]}_share": v / total for k, v in parts.items()},
                "env_steps_per_s": self.env_steps / self.env_s if self.env_s else math.nan}


class TimedEnv(gym.Wrapper):
    """Adds the wall time of every ``step``/``reset`` to ``timings.env_s``."""

    def __init__(self, env: gym.Env, timings: Timings) -> None:
        super().__init__(env)
        self.timings = timings

    def step(self, action):
        start = time.perf_counter()
        out = self.env.step(action)
        self.timings.env_s += time.perf_counter() - start
        self.timings.env_steps += 1
        return out

    def reset(self, **kwargs):
        start = time.perf_counter()
        out = self.env.reset(**kwargs)
        self.timings.env_s += time.perf_counter() - start
        return out


class PhaseTimer(BaseCallback):
    """Times rollout collection (between SB3's rollout start and end hooks); the rest is updates."""

    def __init__(self, timings: Timings) -> None:
        super().__init__()
        self.timings = timings
        self._start = 0.0

    def _on_rollout_start(self) -> None:
        self._start = time.perf_counter()

    def _on_rollout_end(self) -> None:
        self.timings.rollout_s += time.perf_counter() - self._start

    def _on_step(self) -> bool:
        return True
