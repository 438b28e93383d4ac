"""The regularised SVD-DeePC QP of paper eq. (7) in condensed form, as the reference implementation poses it.

With the slack sigma_y = Y_p g - y_ini eliminated into the cost, eq. (7) reads

    minimise  J(g) = ||Y_f g - r||_Q^2 + ||U_f g||_R^2 + lambda_y ||Y_p g - y_ini||^2 + lambda_g ||g||^2
    subject to U_p g = u_ini,  u_min <= U_f g <= u_max,  y_min <= Y_f g <= y_max.

J is a least-squares cost ||A g - b||^2 with A = [sqrt(Q) Y_f; sqrt(R) U_f; sqrt(lambda_y) Y_p;
sqrt(lambda_g) I]; b depends linearly on (y_ini, r). Everything here is in the scaled units of
:mod:`shared.deepc.model`; costs are reported in physical units (they are identical).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.deepc.model import HankelModel
from shared.validate import finite_array


@dataclass(frozen=True)
class ScaledInstance:
    """One solve's data, flattened time-major and scaled.

    Attributes:
        u_ini: (m T_ini,) past inputs / u_scale.
        y_ini: (p T_ini,) past outputs / y_scale.
        ref: (p N,) reference window / y_scale.
    """

    u_ini: np.ndarray
    y_ini: np.ndarray
    ref: np.ndarray

    @property
    def stacked(self) -> np.ndarray:
        """[u_ini; y_ini; ref], the argument of the explicit solution map."""
        return np.concatenate((self.u_ini, self.y_ini, self.ref))


class DeePCProblem:
    """Matrices of eq. (7) built once from a :class:`HankelModel`."""

    def __init__(self, model: HankelModel) -> None:
        self.model = model
        cfg = model.config
        self.config = cfg
        m, p, n, t_ini = model.m, model.p, cfg.horizon, cfg.t_ini
        q = cfg.q_weight * cfg.y_scale_mm**2
        r = cfg.r_weight * cfg.u_scale_steps**2
        ly = cfg.lambda_y * cfg.y_scale_mm**2
        self.sqrt_q, self.sqrt_r, self.sqrt_ly = np.sqrt(q), np.sqrt(r), np.sqrt(ly)
        self.sqrt_lg = np.sqrt(cfg.lambda_g)
        self.A = np.vstack((self.sqrt_q * model.yf, self.sqrt_r * model.uf, self.sqrt_ly * model.yp,
                            self.sqrt_lg * np.eye(model.r)))
        self.row_blocks = (p * n, m * n, p * t_ini, model.r)  # rows of A: Y_f, U_f, Y_p and g blocks
        self.u_lower = np.full(m * n, cfg.u_min_steps / cfg.u_scale_steps)
        self.u_upper = np.full(m * n, cfg.u_max_steps / cfg.u_scale_steps)
        self.y_lower = np.tile(np.asarray(cfg.y_min_mm) / cfg.y_scale_mm, n)
        self.y_upper = np.tile(np.asarray(cfg.y_max_mm) / cfg.y_scale_mm, n)
        self._shapes = ((t_ini, m), (t_ini, p), (n, p))
        self._inv_y = 1.0 / cfg.y_scale_mm

    # -- data of one instance -------------------------------------------------------------------

    def instance(self, u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray) -> ScaledInstance:
        """Validate and scale one solve's data.

        Args:
            u_ini: (T_ini, m) last applied inputs, steps, oldest first.
            y_ini: (T_ini, p) last measured outputs, mm, oldest first.
            ref: (N, p) reference r_t .. r_{t+N-1}, mm.
        """
        cfg, model = self.config, self.model
        try:  # fast path: arrays of the right shapes (one finiteness check for all three)
            if (u_ini.shape, y_ini.shape, ref.shape) == self._shapes:
                flat = np.concatenate((u_ini.ravel() * (1.0 / cfg.u_scale_steps), y_ini.ravel() * self._inv_y,
                                       ref.ravel() * self._inv_y))
                if np.isfinite(flat).all():
                    n_u, n_y = u_ini.size, y_ini.size
                    return ScaledInstance(flat[:n_u], flat[n_u:n_u + n_y], flat[n_u + n_y:])
        except (AttributeError, TypeError):
            pass
        # slow path: find the offending argument and name it
        u_ini = finite_array(u_ini, "u_ini", (cfg.t_ini, model.m))
        y_ini = finite_array(y_ini, "y_ini", (cfg.t_ini, model.p))
        ref = finite_array(ref, "ref", (cfg.horizon, model.p))
        return ScaledInstance(u_ini.ravel() / cfg.u_scale_steps, y_ini.ravel() / cfg.y_scale_mm,
                              ref.ravel() / cfg.y_scale_mm)

    def rhs(self, inst: ScaledInstance) -> np.ndarray:
        """b of the least-squares cost ||A g - b||^2."""
        n_y, n_u, n_p, n_g = self.row_blocks
        return np.concatenate((self.sqrt_q * inst.ref, np.zeros(n_u), self.sqrt_ly * inst.y_ini, np.zeros(n_g)))

    def unscaled(self, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The plan in physical units: (m N,) scaled inputs and (p N,) scaled outputs, time-major, ->
        ((N, m) steps, (N, p) mm)."""
        cfg, model = self.config, self.model
        return (u.reshape(cfg.horizon, model.m) * cfg.u_scale_steps,
                y.reshape(cfg.horizon, model.p) * cfg.y_scale_mm)

    # -- evaluation of a candidate --------------------------------------------------------------

    def cost(self, g: np.ndarray, inst: ScaledInstance) -> float:
        """J(g) of eq. (7), in physical units."""
        residual = self.A @ g - self.rhs(inst)
        return float(residual @ residual)

    def feasibility(self, g: np.ndarray, inst: ScaledInstance) -> float:
        """Largest violation (scaled units) of the equality and the box constraints."""
        u, y = self.model.uf @ g, self.model.yf @ g
        return float(max(
            np.max(np.abs(self.model.up @ g - inst.u_ini)),
            np.max(np.maximum(self.u_lower - u, 0.0)), np.max(np.maximum(u - self.u_upper, 0.0)),
            np.max(np.maximum(self.y_lower - y, 0.0)), np.max(np.maximum(y - self.y_upper, 0.0)),
        ))

    def active_bounds(self, g: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
        """Masks of the input and output bounds that hold with equality (within ``tol``, scaled)."""
        u, y = self.model.uf @ g, self.model.yf @ g
        u_act = (u <= self.u_lower + tol) | (u >= self.u_upper - tol)
        y_act = (y <= self.y_lower + tol) | (y >= self.y_upper - tol)
        return u_act, y_act

    def kkt_stationarity(self, g: np.ndarray, inst: ScaledInstance, tol: float = 1e-9) -> tuple[float, float]:
        """KKT check at ``g`` that needs no solver duals.

        Finds multipliers of the equality and the active bounds by least squares on the
        stationarity condition grad J + C^T lambda = 0, then returns (relative stationarity
        residual, largest multiplier of the wrong sign relative to ||grad J||).
        """
        grad = 2.0 * self.A.T @ (self.A @ g - self.rhs(inst))
        u_act, y_act = self.active_bounds(g, tol)
        u, y = self.model.uf @ g, self.model.yf @ g
        rows = [self.model.up, self.model.uf[u_act], self.model.yf[y_act]]
        # Outward normal sign: +1 at an upper bound, -1 at a lower bound (lambda >= 0 required).
        signs = np.concatenate((np.where(u[u_act] >= self.u_upper[u_act] - tol, 1.0, -1.0),
                                np.where(y[y_act] >= self.y_upper[y_act] - tol, 1.0, -1.0)))
        normals = np.vstack(rows)
        lam, *_ = np.linalg.lstsq(normals.T, -grad, rcond=None)
        scale = max(np.linalg.norm(grad), 1e-300)
        stationarity = np.linalg.norm(grad + normals.T @ lam) / scale
        n_eq = self.model.up.shape[0]
        wrong_sign = np.maximum(-(lam[n_eq:] * signs), 0.0)
        return float(stationarity), float(np.max(wrong_sign, initial=0.0) / scale)
