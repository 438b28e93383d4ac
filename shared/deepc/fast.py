"""Exact fast solver: precomputed explicit map plus a warm-started dual active-set fallback.

Build once (start-up):
  * null space of the hard equality U_p g = u_ini: U_p^T = [Y Z] R_e, so g = E u_ini + Z z with
    E = Y R_e^{-T} (minimum-norm particular solution) and Z an orthonormal null-space basis;
  * QR of the reduced least-squares matrix A Z = Q_1 R_1. The cost becomes ||v||^2 + const with
    v = R_1 z - Q_1^T (b - A E u_ini), which is perfectly conditioned.
Per solve: the unconstrained optimum (v = 0) is a fixed linear map of (u_ini, y_ini, r): one
mat-vec for u* and y*. If it respects every bound it is the exact solution. Otherwise the
least-distance problem  min ||v||^2  s.t.  lo - u* <= G_u v <= hi - u*  (and the same for y) is
solved exactly by DAQP, warm-started from the previous active set.
"""

from __future__ import annotations

import daqp
import numpy as np
import scipy.linalg as sla

from shared.deepc.plan import Plan
from shared.deepc.problem import DeePCProblem
from shared.errors import SolverError

_BOUND_TOL = 1e-12  # scaled units; an unconstrained optimum this close to a bound counts as inside
_DAQP_SETTINGS = {"primal_tol": 1e-11, "dual_tol": 1e-12, "iter_limit": 2000}


class FastSolver:
    """Explicit map + DAQP backend (``fast``)."""

    name = "fast"

    def __init__(self, problem: DeePCProblem) -> None:
        self.problem = problem
        model = problem.model
        n_eq = model.up.shape[0]
        if model.r <= n_eq:
            raise SolverError(f"r = {model.r} leaves no freedom beyond the {n_eq} past-input equalities")
        q_e, r_e = np.linalg.qr(model.up.T, mode="complete")
        r_e = r_e[:n_eq]
        if np.min(np.abs(np.diag(r_e))) <= 1e-12 * np.max(np.abs(np.diag(r_e))):
            raise SolverError("U_p is rank deficient: the data do not excite the past inputs")
        range_basis, null_basis = q_e[:, :n_eq], q_e[:, n_eq:]
        particular = sla.solve_triangular(r_e, range_basis.T).T  # E = Y R_e^{-T}, (r, n_eq)
        q_1, r_1 = np.linalg.qr(problem.A @ null_basis)
        z_map = null_basis @ sla.solve_triangular(r_1, np.eye(r_1.shape[0]))  # Z R_1^{-1}, (r, r - n_eq)
        # b = B [y_ini; ref]: pick the rows of Q_1^T that meet b's nonzero blocks.
        n_y, n_u, n_p, _ = problem.row_blocks
        q_ref = q_1[:n_y].T * problem.sqrt_q
        q_yini = q_1[n_y + n_u:n_y + n_u + n_p].T * problem.sqrt_ly
        affine_u = particular - z_map @ (q_1.T @ (problem.A @ particular))
        self._g_map = np.hstack((affine_u, z_map @ q_yini, z_map @ q_ref))  # g* = M_g [u_ini; y_ini; ref]
        self._g_of_v = z_map
        uy = np.vstack((model.uf, model.yf))
        self._uy_map = uy @ self._g_map  # (mN + pN, n_eq + pT_ini + pN)
        self._uy_of_v = uy @ z_map
        self._lower = np.concatenate((problem.u_lower, problem.y_lower))
        self._upper = np.concatenate((problem.u_upper, problem.y_upper))
        self._n_u = n_u
        self._qp: daqp.Model | None = None

    def __getstate__(self) -> dict:
        """A copy (pickled, e.g. for a training job's process) starts cold: DAQP's workspace, the
        warm start, stays behind (it cannot be pickled, and a copy must not depend on past solves)."""
        return self.__dict__ | {"_qp": None}

    def solve(self, u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray, *, want_g: bool = False) -> Plan:
        """Exact solution of eq. (7); see the module docstring. Shapes as :class:`shared.deepc.plan.Solver`."""
        inst = self.problem.instance(u_ini, y_ini, ref)
        x = inst.stacked
        uy = self._uy_map @ x
        low_gap, high_gap = self._lower - uy, self._upper - uy
        iterations, active = 0, 0
        v = None
        if np.any(low_gap > _BOUND_TOL) or np.any(high_gap < -_BOUND_TOL):
            v, iterations, active = self._solve_ldp(low_gap, high_gap)
            uy = uy + self._uy_of_v @ v
        g = None
        if want_g:
            g = self._g_map @ x
            if v is not None:
                g = g + self._g_of_v @ v
        return self._plan(uy, active, iterations, g)

    def _solve_ldp(self, low_gap: np.ndarray, high_gap: np.ndarray) -> tuple[np.ndarray, int, int]:
        if self._qp is None:
            qp = daqp.Model()
            n = self._uy_of_v.shape[1]
            flag, _ = qp.setup(np.eye(n), np.zeros(n), np.ascontiguousarray(self._uy_of_v), high_gap, low_gap)
            if flag < 0:
                # Keep no half-built model: the next solve must set up afresh, not update it.
                raise SolverError(f"DAQP set-up failed (exit flag {flag})")
            qp.settings = _DAQP_SETTINGS
            self._qp = qp
        else:
            self._qp.update(bupper=high_gap, blower=low_gap)  # keeps the last active set: warm start
        v, _, flag, info = self._qp.solve()
        if flag < 1:
            self._qp = None  # start cold next time
            raise SolverError(f"DAQP failed with exit flag {flag} (infeasible bounds or iteration limit)")
        active = int(np.count_nonzero(info["lam"]))
        return np.asarray(v), int(info["iterations"]), active

    def _plan(self, uy: np.ndarray, active: int, iterations: int, g: np.ndarray | None) -> Plan:
        u, y = self.problem.unscaled(uy[: self._n_u], uy[self._n_u:])
        return Plan(u, y, active, self.name, iterations, g)
