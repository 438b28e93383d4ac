"""General reference backend: the condensed QP of eq. (7) handed to the Clarabel interior-point solver.

It knows nothing of the structure the fast backend exploits, so the two can check each other.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from shared.deepc.plan import Plan
from shared.deepc.problem import DeePCProblem
from shared.errors import SolverError

_OK = {clarabel.SolverStatus.Solved}
# A bound counts as active within this distance (scaled units): the interior-point solution stops
# about 1e-6 inside a bound it holds at the default tolerance, past a tighter count's reach.
ACTIVE_TOL = 1e-5


class ClarabelSolver:
    """Clarabel backend (``clarabel``); ``tol`` sets its gap and feasibility tolerances."""

    name = "clarabel"

    def __init__(self, problem: DeePCProblem, tol: float = 1e-8) -> None:
        self.problem = problem
        model = problem.model
        a = problem.A
        self._p = sp.csc_matrix(np.triu(2.0 * a.T @ a))
        bounds = np.vstack((model.uf, -model.uf, model.yf, -model.yf))
        self._a = sp.csc_matrix(np.vstack((model.up, bounds)))
        self._h = np.concatenate((problem.u_upper, -problem.u_lower, problem.y_upper, -problem.y_lower))
        self._cones = [clarabel.ZeroConeT(model.up.shape[0]), clarabel.NonnegativeConeT(bounds.shape[0])]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
        settings.tol_ktratio = min(settings.tol_ktratio, tol)
        settings.max_iter = 200
        self._settings = settings

    def solve(self, u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray, *, want_g: bool = False) -> Plan:
        """Solve eq. (7) from scratch; shapes as :class:`shared.deepc.plan.Solver`."""
        problem = self.problem
        inst = problem.instance(u_ini, y_ini, ref)
        q = -2.0 * problem.A.T @ problem.rhs(inst)
        b = np.concatenate((inst.u_ini, self._h))
        solver = clarabel.DefaultSolver(self._p, q, self._a, b, self._cones, self._settings)
        solution = solver.solve()
        if solution.status not in _OK:
            raise SolverError(f"Clarabel: {solution.status}")
        g = np.asarray(solution.x)
        u, y = problem.unscaled(problem.model.uf @ g, problem.model.yf @ g)
        u_act, y_act = problem.active_bounds(g, tol=ACTIVE_TOL)
        return Plan(u, y, int(u_act.sum() + y_act.sum()), self.name, int(solution.iterations),
                    g if want_g else None)
