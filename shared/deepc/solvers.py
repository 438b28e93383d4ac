"""Backend registry: ``make_solver("fast" | "clarabel", problem)``."""

from __future__ import annotations

from typing import get_args

from shared.deepc.clarabel_backend import ClarabelSolver
from shared.deepc.fast import FastSolver
from shared.deepc.plan import Solver
from shared.deepc.problem import DeePCProblem
from shared.errors import InputError
from shared.messages import Backend

BACKENDS = get_args(Backend)


def make_solver(name: str, problem: DeePCProblem) -> Solver:
    """Build the named backend for ``problem`` (factorisations happen here, once)."""
    if name == "fast":
        return FastSolver(problem)
    if name == "clarabel":
        return ClarabelSolver(problem)
    raise InputError("backend", f"unknown solver backend {name!r}; choose one of {', '.join(BACKENDS)}")
