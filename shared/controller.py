"""Assemble the controller stack: data set -> Hankel model -> QP -> solver backend -> loop."""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path

from shared.arm.params import ArmParams
from shared.dataset import Dataset, collect
from shared.deepc.config import DeePCConfig
from shared.deepc.model import HankelModel, build_model
from shared.deepc.plan import Solver
from shared.deepc.problem import DeePCProblem
from shared.deepc.solvers import make_solver
from shared.errors import InputError
from shared.trigger.loop import EventTriggeredLoop

log = logging.getLogger(__name__)


@dataclass
class Controller:
    """A ready SVD-DeePC controller: its data, model, QP and solver."""

    dataset: Dataset
    model: HankelModel
    problem: DeePCProblem
    solver: Solver

    def loop(self, max_reuse: int | None = None) -> EventTriggeredLoop:
        """A fresh event-triggered loop around this controller's solver."""
        return EventTriggeredLoop(self.solver.solve, self.model.config, max_reuse=max_reuse)

    def with_backend(self, backend: str) -> Controller:
        """The same data model with another solver backend."""
        return Controller(self.dataset, self.model, self.problem, make_solver(backend, self.problem))


def load_dataset(path: Path | None, data_seed: int = 0, arm: ArmParams | None = None) -> Dataset:
    """The data set at ``path``, or a fresh ramp-and-hold collection with ``data_seed``."""
    if path is not None:
        return Dataset.load(path)
    log.info("collecting the ramp-and-hold data set (seed %d)", data_seed)
    return collect(arm or ArmParams(), seed=data_seed)


def build_controller(dataset: Dataset, config: DeePCConfig | None = None, backend: str = "fast") -> Controller:
    """Hankel model, SVD reduction, QP matrices and the chosen backend, built once."""
    config = config or DeePCConfig()
    try:
        model = build_model(dataset.u_steps, dataset.y_mm, config)
    except InputError as exc:
        if dataset.path is None:
            raise
        raise InputError(exc.field, f"{exc.message} (data set {dataset.path})") from None
    log.info("Hankel %dx%d, numerical rank %d, kept r = %d", (model.m + model.p) * config.depth,
             len(dataset.u_steps) - config.depth + 1, model.rank, model.r)
    problem = DeePCProblem(model)
    return Controller(dataset, model, problem, make_solver(backend, problem))


def default_controller(data_seed: int = 0) -> Controller:
    """The paper's controller on a fresh ramp-and-hold data set, built once per process and seed."""
    return _controller(int(data_seed))


@functools.lru_cache(maxsize=4)
def _controller(data_seed: int) -> Controller:
    return build_controller(load_dataset(None, data_seed))
