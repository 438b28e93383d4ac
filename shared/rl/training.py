"""Train one RL trigger (DQN, A2C or PPO from stable-baselines3) on ``SoftArmTrigger-v0``.

``run_training(config, out_dir)`` writes into ``out_dir``:

* ``policy.zip``: the selected policy (see ``selection``), loadable by ``etdeepc evaluate --policy``;
* ``final.zip``: the weights at the end of training;
* ``curve.csv``: one row per training episode (return, trigger rate, RMSE, validation columns);
* ``config.json``: the full configuration, resolved hyperparameters, seed, versions, git revision,
  the selected checkpoint and the wall time.

A run stopped before its end (Ctrl-C or SIGTERM, a cancelled job, an error) writes no ``config.json``; it
leaves ``interrupted.json`` (the configuration, the steps done, why it stopped, provenance), its
weights at that step as ``interrupted.zip`` and the best validation checkpoint so far as
``best_so_far.zip``, both loadable by ``etdeepc evaluate --policy``, beside ``curve.csv``.

Checkpoint selection (``selection="validation"``) evaluates the greedy policy every
``validate_every`` episodes on :func:`shared.rl.curriculum.validation_references` (never the test
circle) and keeps the best mean score; ``"last"`` keeps the final weights.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import torch as th
from pydantic import BaseModel, ConfigDict, Field
from stable_baselines3.common.callbacks import CallbackList

from shared.controller import Controller, default_controller
from shared.errors import EtdeepcError, InputError
from shared.files import write_text_atomically
from shared.limits import MAX_ENV_EPISODE_STEPS, MAX_RHO, MAX_TRAIN_STEPS, Seed
from shared.provenance import provenance
from shared.rl.agents import Algo, hyperparameters, make_model
from shared.rl.callbacks import CurveRecorder, PhaseTimer, ProgressReporter, TimedEnv, Timings
from shared.rl.config import EnvConfig, NormalisationConfig, RandomisationConfig, ReferenceConfig
from shared.rl.curriculum import VALIDATION_SEED_BASE, validation_references
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.evaluation import evaluate, mean_metrics, score
from shared.rl.policy_io import learned, save_policy
from shared.trigger.loop import SolveFn

log = logging.getLogger(__name__)


MAX_TRAIN_SEED = 2**32 - 1  # stable-baselines3 seeds numpy's global generator, which takes 32 bits


class TrainConfig(BaseModel):
    """Everything that defines a training run (recorded in ``config.json``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    algo: Algo = Field(description="dqn | a2c | ppo")
    rho: float = Field(gt=0, le=MAX_RHO, description="price of one solve in the reward")
    seed: int = Field(0, ge=0, le=MAX_TRAIN_SEED, description="seed of the networks, exploration, references and noise")
    steps: int = Field(50_000, ge=1, le=MAX_TRAIN_STEPS,
                       description="environment steps (250 episodes of 200 by default); PPO and "
                       "A2C train whole n_steps rollouts, so they round up (config.json: steps_run)")
    episode_steps: int = Field(200, ge=2, le=MAX_ENV_EPISODE_STEPS, description="steps per episode")
    reference: ReferenceConfig = ReferenceConfig()
    randomisation: RandomisationConfig = RandomisationConfig()
    normalisation: NormalisationConfig = NormalisationConfig()
    selection: Literal["validation", "last"] = Field(
        "validation", description="keep the best checkpoint on the validation references, or the last")
    validate_every: int = Field(10, ge=1, description="episodes between validations")
    validation_seeds: int = Field(1, ge=1, description="noise seeds per validation reference")
    hyper: dict[str, Any] = Field(default_factory=dict, description="overrides of the algorithm's settings")
    data_seed: Seed = Field(0, description="noise seed of the ramp-and-hold data set")
    torch_threads: int = Field(1, ge=1, description="torch intra-op threads (1: small nets, parallel runs)")

    def env_config(self) -> EnvConfig:
        """The MDP this run trains on."""
        return EnvConfig(rho=self.rho, episode_steps=self.episode_steps, reference=self.reference,
                         randomisation=self.randomisation, normalisation=self.normalisation)


def replaces_best(value: float, best: dict[str, Any] | None) -> tuple[bool, int]:
    """Whether a checkpoint with validation score ``value`` replaces ``best``, and how many
    checkpoints then share the kept score.

    A tie goes to the later checkpoint: the same validation score after more training. (Policies
    that always solve score exactly alike, so at small rho every checkpoint ties.)
    """
    if best is None or value > best["val_score"]:
        return True, 1
    if value == best["val_score"]:
        return True, best.get("ties", 1) + 1
    return False, best.get("ties", 1)


class _Validator:
    """Scores the current greedy policy on the validation references and keeps the best weights."""

    def __init__(self, model, env: SoftArmTriggerEnv, meta: dict, out_dir: Path, config: TrainConfig,
                 solve: SolveFn | None, timings: Timings) -> None:
        self.model, self.env, self.meta, self.config, self.solve = model, env, meta, config, solve
        self.references = validation_references(env.params, config.episode_steps)
        self.seeds = [VALIDATION_SEED_BASE + k for k in range(config.validation_seeds)]
        self.best_path = out_dir / "best.part.zip"
        self.best: dict[str, Any] | None = None
        self.timings = timings

    def __call__(self, episode: int, timesteps: int, trained_timesteps: int) -> dict | None:
        if episode % self.config.validate_every:
            return None
        return self.check(episode, timesteps, trained_timesteps)

    def check(self, episode: int, timesteps: int, trained_timesteps: int) -> dict:
        """Score the weights as they are after ``episode`` (``timesteps`` collected, updates from the
        first ``trained_timesteps``: see :class:`CurveRecorder`); keep them if they are the best."""
        start = time.perf_counter()
        policy = learned(self.model, self.meta, "candidate")
        runs = [r for rs in evaluate(self.env.controller, policy, self.references, self.seeds, self.config.rho,
                                     self.solve, self.env.config.weight).values() for r in rs]
        value = float(sum(score(r, self.config.rho, self.env.nominal_scales()) for r in runs) / len(runs))
        means = mean_metrics(runs)
        row = {"val_score": value, "val_trigger_rate": means["trigger_rate"], "val_rmse_mm": means["rmse_mm"]}
        keep, ties = replaces_best(value, self.best)
        if keep:
            self.model.save(self.best_path)
            self.best = {"episode": episode, "timesteps": timesteps, "trained_timesteps": trained_timesteps,
                         "ties": ties} | row
        self.timings.validation_s += time.perf_counter() - start
        return row


INTERRUPTED = "interrupted.json"


def interrupted_steps(out_dir: Path) -> int | None:
    """The steps a run stopped in ``out_dir`` had run, as its ``interrupted.json`` says; None without one."""
    try:
        return int(json.loads((Path(out_dir) / INTERRUPTED).read_text())["steps_run"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _weights_finite(model) -> bool:
    """Whether every weight of ``model``'s networks is finite (a diverged update leaves NaN or inf)."""
    return all(bool(th.isfinite(p).all()) for p in model.policy.parameters())


def _keep_interrupted(model, meta: dict, validator: _Validator, config: TrainConfig, out_dir: Path,
                      exc: BaseException, wall_s: float) -> None:
    """Write what a run stopped at ``model.num_timesteps`` leaves (module docstring); a failure to
    write it is logged, so that the exception that stopped the run is the one raised."""
    try:
        steps = model.num_timesteps
        files = {"weights": "interrupted.zip", "curve": "curve.csv"}
        save_policy(model, out_dir / files["weights"], meta | {"checkpoint": "interrupted", "timesteps": steps})
        if validator.best is not None and validator.best_path.is_file():
            best = type(model).load(validator.best_path, device="cpu")
            files["best_so_far"] = "best_so_far.zip"
            save_policy(best, out_dir / files["best_so_far"], meta | {"checkpoint": "validation", **validator.best})
            validator.best_path.unlink()
        record = {"config": config.model_dump(mode="json"), "steps_run": steps, "wall_s": wall_s,
                  "stopped_by": ": ".join(part for part in (type(exc).__name__, str(exc)) if part),
                  "best_so_far": validator.best, "files": files, "provenance": provenance(seed=config.seed)}
        write_text_atomically(out_dir / INTERRUPTED, json.dumps(record, indent=2, default=str) + "\n")
        kept = "its weights and best checkpoint so far are" if "best_so_far" in files else \
            "its weights are (no validation had run yet)"
        log.warning("%s rho=%g seed=%d stopped at step %d of %d: %s in %s", config.algo, config.rho, config.seed,
                    steps, config.steps, kept, out_dir)
    except Exception:
        log.exception("could not keep the interrupted run's files in %s", out_dir)


def run_training(config: TrainConfig, out_dir: Path, on_progress: Callable[[int, int], None] | None = None,
                 solve: SolveFn | None = None, *, timings: Timings | None = None,
                 controller: Controller | None = None) -> Path:
    """Train as ``config`` says and write the run's files (module docstring); returns the policy file.

    Args:
        config: the run.
        out_dir: output directory (created).
        on_progress: called with (steps done, steps total) every 100 steps.
        solve: replaces the in-process DeePC solver call (``Solver.solve`` without ``want_g``) in the
            training and validation episodes (normalisation calibration stays in-process).
        timings: filled with where the wall time went (env, rollouts, updates, validation).
        controller: the DeePC stack built from ``config.data_seed``'s data set (default: built here,
            once per process), e.g. one built ahead and handed to a job's process.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("out", f"{out_dir} is a file, not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    timings = timings if timings is not None else Timings()
    th.set_num_threads(config.torch_threads)
    hyper = hyperparameters(config.algo, config.hyper)
    env = SoftArmTriggerEnv(config.env_config(), controller=controller or default_controller(config.data_seed),
                            solve=solve)
    model = make_model(TimedEnv(env, timings), hyper, config.seed)
    scales = env.nominal_scales()
    meta = {"algo": config.algo, "rho": config.rho, "seed": config.seed, "env": config.env_config().model_dump(),
            "scales": None if scales is None else scales.to_dict(), "hyper": hyper.model_dump(),
            "eval_temperature": getattr(hyper, "eval_temperature", None), "data_seed": config.data_seed}
    validator = _Validator(model, env, meta, out_dir, config, solve, timings)
    curve = CurveRecorder(out_dir / "curve.csv", validator if config.selection == "validation" else None)
    callbacks = [curve, PhaseTimer(timings)]
    if on_progress is not None:
        callbacks.append(ProgressReporter(on_progress, config.steps))
    # of an earlier run into this directory (the checkpoint in the making too, of a worker that was killed)
    for stale in (INTERRUPTED, "interrupted.zip", "best_so_far.zip", validator.best_path.name):
        (out_dir / stale).unlink(missing_ok=True)
    start = time.perf_counter()
    try:
        model.learn(total_timesteps=config.steps, callback=CallbackList(callbacks))
        if not _weights_finite(model):  # PPO and A2C raise on NaN logits; DQN's argmax goes on choosing 0
            raise FloatingPointError("the network weights are no longer finite")
    except BaseException as exc:
        _keep_interrupted(model, meta, validator, config, out_dir, exc, time.perf_counter() - start)
        if isinstance(exc, Exception) and not _weights_finite(model):
            raise EtdeepcError(f"{config.algo} rho={config.rho:g} seed={config.seed}: training diverged at step "
                               f"{model.num_timesteps} (the network weights are no longer finite); lower the "
                               f"learning rates (hyper {hyper.model_dump()})") from None
        raise
    before = timings.validation_s
    final_check = (validator.check(curve.episodes, model.num_timesteps, model.num_timesteps)
                   if config.selection == "validation" else None)
    timings.final_validation_s = timings.validation_s - before
    timings.total_s = time.perf_counter() - start
    save_policy(model, out_dir / "final.zip", meta | {"checkpoint": "final", "timesteps": model.num_timesteps})
    policy_path = out_dir / "policy.zip"
    if validator.best is None:
        shutil.copyfile(out_dir / "final.zip", policy_path)
    else:
        best = type(model).load(validator.best_path, device="cpu")
        save_policy(best, policy_path, meta | {"checkpoint": "validation", **validator.best})
        validator.best_path.unlink(missing_ok=True)
    record = {"config": config.model_dump(mode="json"), "hyperparameters": hyper.model_dump(),
              "seed": config.seed, "selected": validator.best or {"checkpoint": "final"},
              "final_validation": final_check, "validation_references": list(validator.references),
              "validation_seeds": validator.seeds, "scales": meta["scales"], "episodes": curve.episodes,
              "steps_run": model.num_timesteps,
              "timings": timings.summary(), "files": {"policy": policy_path.name, "final": "final.zip",
                                                      "curve": "curve.csv"},
              "provenance": provenance(seed=config.seed)}
    write_text_atomically(out_dir / "config.json", json.dumps(record, indent=2, default=str) + "\n")
    log.info("%s rho=%g seed=%d: %d steps in %.1f s, selected %s", config.algo, config.rho, config.seed,
             model.num_timesteps, timings.total_s, record["selected"])
    return policy_path
