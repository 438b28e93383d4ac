"""Table I sweep: one cell = train one (algorithm, rho, seed) and evaluate it on the test circle.

A cell's directory holds the training run's files and ``result.json``, written last and
atomically, so an interrupted sweep resumes by skipping the cells that have one. A cell trained
as asked but evaluated otherwise (other noise seeds, Clarabel timing added or dropped) is
evaluated again without retraining; one trained otherwise is refused. Each policy is
evaluated as its algorithm is tested (PPO and DQN greedy, A2C sampled at its evaluation
temperature) on the paper's circle over ``eval_seeds`` (noise seeds) with the fast backend; for
PPO the decision time is also measured with the Clarabel backend (the paper's cost profile).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from shared.arm.params import ArmParams
from shared.controller import Controller, default_controller
from shared.episode import twin_episode
from shared.errors import EtdeepcError, InputError
from shared.files import write_text_atomically
from shared.limits import MAX_RHO, MAX_TRAIN_STEPS
from shared.provenance import provenance
from shared.references import circle
from shared.rl.agents import Algo
from shared.rl.config import ALGOS, validated
from shared.rl.evaluation import mean_metrics
from shared.rl.policy_io import load_policy
from shared.rl.training import MAX_TRAIN_SEED, TrainConfig, run_training

log = logging.getLogger(__name__)

METRICS = ("return", "trigger_rate", "rmse_mm", "rmse_full_mm", "decision_time_s", "solves")


class SweepConfig(BaseModel):
    """The grid and how each cell is evaluated."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    algos: list[Algo] = Field(["dqn", "a2c", "ppo"], min_length=1, description="algorithms")
    rhos: list[Annotated[float, Field(gt=0, le=MAX_RHO)]] = Field([0.1, 0.5, 1.0], min_length=1,
                                                                  description="trigger prices (> 0)")
    seeds: list[Annotated[int, Field(ge=0, le=MAX_TRAIN_SEED)]] = Field([0, 1, 2, 3, 4], min_length=1,
                                                                        description="training seeds")
    steps: int = Field(50_000, ge=1, le=MAX_TRAIN_STEPS, description="environment steps per run")
    eval_seeds: list[int] = Field([0, 1, 2, 3, 4], min_length=1, description="noise seeds of test episodes")
    clarabel_algos: list[Algo] = Field(["ppo"], description="algorithms also timed with the Clarabel backend")
    train: dict[str, Any] = Field(default_factory=dict, description="further TrainConfig fields for every cell")


@dataclass(frozen=True)
class Cell:
    """One (algorithm, rho, seed) of the grid."""

    algo: str
    rho: float
    seed: int

    @property
    def name(self) -> str:
        """Directory name of the cell, e.g. ``ppo_rho0.5_seed0``."""
        return f"{self.algo}_rho{self.rho:g}_seed{self.seed}"

    def train_config(self, sweep: SweepConfig) -> TrainConfig:
        """The cell's training run; raises :class:`InputError` naming a bad ``train`` field."""
        return validated(TrainConfig, {"algo": self.algo, "rho": self.rho, "seed": self.seed, "steps": sweep.steps,
                                       **sweep.train})

    def evaluation(self, sweep: SweepConfig) -> dict[str, list[int]]:
        """Noise seeds of the cell's test episodes, per backend."""
        return {"fast": sweep.eval_seeds, "clarabel": sweep.eval_seeds[:1] if self.algo in sweep.clarabel_algos else []}


def cells(sweep: SweepConfig) -> list[Cell]:
    """Every cell, DQN first (the slowest), so parallel workers finish together."""
    order = sorted(sweep.algos, key=ALGOS.index)
    return [Cell(a, r, s) for a in order for r in sweep.rhos for s in sweep.seeds]


def finished(directory: Path, config: TrainConfig) -> dict | None:
    """The cell's result when it was completed with the same configuration; None when not done yet."""
    path = directory / "result.json"
    if not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        result = None
    if not isinstance(result, dict) or not isinstance(result.get("train_config", {}), dict):
        raise InputError(str(path), "is not a cell result of etdeepc sweep (damaged?); delete it to run the cell again")
    wanted, found = config.model_dump(mode="json"), result.get("train_config") or {}
    if found != wanted:
        differ = ", ".join(f"{k} {found.get(k, '(absent)')!r} there, {wanted.get(k, '(absent)')!r} now"
                           for k in sorted(set(found) | set(wanted)) if found.get(k) != wanted.get(k))
        raise InputError(str(path), f"was produced with another configuration ({differ}); use another --out "
                                    "or delete it")
    return result


def write_json(path: Path, record: dict) -> None:
    """Write ``record`` to ``path`` atomically (a killed sweep never leaves half a file)."""
    write_text_atomically(path, json.dumps(record, indent=2) + "\n")


def evaluated_as(result: dict) -> dict[str, list[int]]:
    """Noise seeds per backend that a cell's ``result.json`` was evaluated on (see :meth:`Cell.evaluation`);
    none for a backend whose entry is missing or malformed, so that the cell is evaluated again."""
    def seeds(entry: object) -> list[int]:
        return entry.get("seeds", []) if isinstance(entry, dict) else []
    return {"fast": seeds(result.get("fast")), "clarabel": seeds(result.get("clarabel"))}


def check_cells(sweep: SweepConfig, out: Path) -> int:
    """Validate every cell's configuration and refuse cells done otherwise, before any work starts.

    Returns the number of cells already finished as asked.
    """
    done = 0
    for cell in cells(sweep):
        result = finished(Path(out) / "runs" / cell.name, cell.train_config(sweep))
        done += result is not None and evaluated_as(result) == cell.evaluation(sweep)
    return done


@functools.lru_cache(maxsize=2)
def controller_for(backend: str, data_seed: int) -> Controller:
    """The DeePC stack of the data set of ``data_seed`` with ``backend`` (the last two kept)."""
    controller = default_controller(data_seed)
    return controller if backend == "fast" else controller.with_backend(backend)


def evaluate_policy(policy, rho: float, seeds: list[int], backend: str = "fast", data_seed: int = 0) -> dict:
    """Mean metrics (and the per-seed ones) of a policy on the paper's circle."""
    controller = controller_for(backend, data_seed)
    reference = circle(ArmParams())
    runs = [twin_episode(controller, policy, reference, seed, rho).metrics() for seed in seeds]
    return {"mean": {k: v for k, v in mean_metrics(runs).items() if k in METRICS}, "runs": runs,
            "seeds": seeds, "backend": backend}


@contextlib.contextmanager
def _working_on(directory: Path) -> Iterator[None]:
    """Hold ``directory``'s lock (the directory itself, so no lock file is left behind) while a cell
    is worked on; another sweep on the same cell is an :class:`EtdeepcError` (the lock goes with its
    holder's process, however it ends)."""
    directory.mkdir(parents=True, exist_ok=True)
    handle = os.open(directory, os.O_RDONLY)
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EtdeepcError(f"{directory}: another sweep is working on this cell") from None
        yield
    finally:
        os.close(handle)


def run_cell(cell: Cell, sweep: SweepConfig, out: Path) -> dict:
    """Train (unless done) and evaluate (unless done so) one cell; writes and returns its ``result.json``."""
    directory = Path(out) / "runs" / cell.name
    with _working_on(directory):
        return _run_cell(cell, sweep, directory)


def _run_cell(cell: Cell, sweep: SweepConfig, directory: Path) -> dict:
    config = cell.train_config(sweep)
    done = finished(directory, config)
    seeds = cell.evaluation(sweep)
    if done is not None and evaluated_as(done) == seeds:
        return done | {"skipped": True}
    if done is None:
        run_training(config, directory)
    else:
        log.info("%s: trained as asked, evaluated on %s; evaluating on %s", cell.name, evaluated_as(done), seeds)
    policy = load_policy(directory / "policy.zip")
    result: dict[str, Any] = {"cell": cell.name, "algo": cell.algo, "rho": cell.rho, "seed": cell.seed,
                              "train_config": config.model_dump(mode="json"),
                              "fast": evaluate_policy(policy, cell.rho, seeds["fast"], "fast", config.data_seed)}
    if seeds["clarabel"]:
        result["clarabel"] = evaluate_policy(policy, cell.rho, seeds["clarabel"], "clarabel", config.data_seed)
    training = json.loads((directory / "config.json").read_text())
    result |= {"selected": training["selected"], "training_s": training["timings"]["total_s"],
               "provenance": training["provenance"], "evaluation_provenance": provenance(seeds=sweep.eval_seeds)}
    write_json(directory / "result.json", result)
    log.info("%s: trigger %.1f %%, RMSE %.3f mm", cell.name, 100 * result["fast"]["mean"]["trigger_rate"],
             result["fast"]["mean"]["rmse_mm"])
    return result


def periodic_baseline(seeds: list[int], backend: str, data_seed: int = 0) -> dict:
    """Periodic DeePC on the circle over ``seeds`` with ``backend`` (return at rho = 0: tracking only)."""
    from shared.trigger.policies import PeriodicPolicy

    return evaluate_policy(PeriodicPolicy(), 0.0, seeds, backend, data_seed)

