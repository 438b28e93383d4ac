"""Inverse kinematics: bending angle and direction -> tendon lengths (static model, eqs. S1-S4, tensions >= 0).

The equations are those of :mod:`shared.arm.fk` (Qi et al.'s static model, numbered as in docs/core.md).

The reference minimises sum_i T_i^2 subject to equations S1-S4 with T_i >= 0, then reads the lengths
off equation S5. The minimiser leaves the tendon opposite the bending direction slack (T_j = 0),
so we solve that active set exactly instead of running a general NLP: with t0_i the only unknowns
(kc_i follows from eq. S3, T_i from eq. S4), T_j(t0_j) = 0 fixes t0_j and the two moment equations
fix the other two. Every choice of slack tendon is tried and the feasible one with the smallest
sum T_i^2 is kept, which is the KKT point of the reference problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, fsolve

from shared.arm.params import TendonModel
from shared.errors import InputError

_TENSION_TOL_N = 1e-9
_RESIDUAL_TOL = 1e-10
_CONVERGED_RESIDUAL_TOL = 1e-6  # relative moment residual a converged fsolve answer must also meet
# Below this bending angle the exact equations lose their accuracy to round-off (their moment
# residuals do not shrink with k_b) and the small-curvature limit is used; it agrees with the
# exact answer to 1e-7 steps up to 1e-3 rad.
_SMALL_THETA_RAD = 1e-4


@dataclass(frozen=True, slots=True)
class IKSolution:
    """Tendon state that realises a pose.

    Attributes:
        lengths_mm: (3,) tendon lengths from eq. S5.
        tensions_n: (3,) tendon tensions; the slack tendon carries zero.
        t0_rad: (3,) entry angles.
    """

    lengths_mm: np.ndarray
    tensions_n: np.ndarray
    t0_rad: np.ndarray


class InverseKinematics:
    """Exact solver of the reference IK problem for one module."""

    def __init__(self, module: TendonModel) -> None:
        self.module = module
        self._angles = np.asarray(module.tendon_angles_rad)

    def solve(self, theta_rad: float, direction_rad: float) -> IKSolution:
        """Tendon lengths for bending angle ``theta_rad`` in [0, pi) and direction ``direction_rad``."""
        if not (math.isfinite(theta_rad) and math.isfinite(direction_rad)):
            raise InputError("theta_rad/direction_rad", f"non-finite pose ({theta_rad}, {direction_rad})")
        if not 0.0 <= theta_rad < math.pi:
            raise InputError("theta_rad", f"{theta_rad} outside [0, pi)")
        length = self.module.length_mm
        if theta_rad < 1e-9:
            return IKSolution(np.full(3, length), np.zeros(3), np.zeros(3))
        kb = theta_rad / length
        if theta_rad < _SMALL_THETA_RAD:
            return self._small_curvature(kb, direction_rad)
        best: IKSolution | None = None
        # The tendon most opposite the bending direction first: it is slack in the answer.
        opposition = np.abs(np.angle(np.exp(1j * (self._angles - direction_rad))))
        for slack in np.argsort(-opposition):
            candidate = self._solve_with_slack(kb, direction_rad, int(slack))
            if candidate is None or np.any(candidate.tensions_n < -_TENSION_TOL_N):
                continue
            if best is None or np.sum(candidate.tensions_n**2) < np.sum(best.tensions_n**2):
                best = candidate
        if best is None:
            raise InputError("theta_rad", f"no tendon state realises theta={theta_rad:.4f} rad")
        return best

    def _small_curvature(self, kb: float, direction: float) -> IKSolution:
        """First-order limit k_b -> 0 of the answer, for bending angles below ``_SMALL_THETA_RAD``.

        The entry angles vanish to this order, eq. S5 becomes L - l_i = L d k_b cos(a_i - g), and
        the tensions solve the moment equations S1-S2 with one tendon slack (the non-negative
        choice with the smallest sum T_i^2, as in the exact solve).
        """
        m = self.module
        b = self._angles - direction
        lengths = m.length_mm * (1.0 - m.tendon_offset_mm * kb * np.cos(b))
        best: np.ndarray | None = None
        for slack in range(3):
            pulling = [i for i in range(3) if i != slack]
            moment_arms = np.array([np.cos(b[pulling]), np.sin(b[pulling])])
            tensions = np.zeros(3)
            scale = m.bending_stiffness_n_mm2 * kb / m.tendon_offset_mm  # N, the size of the tensions
            tensions[pulling] = np.linalg.solve(moment_arms, [scale, 0.0])
            # Round-off only: an absolute tolerance would let a truly negative tension win at these sizes.
            if np.all(tensions >= -1e-12 * scale) and (best is None or np.sum(tensions**2) < np.sum(best**2)):
                best = tensions
        if best is None:  # cannot happen: two of the three tendons span every direction
            raise InputError("direction_rad", f"no tendon pair realises direction {direction}")
        return IKSolution(lengths, best, np.zeros(3))

    # -- the per-tendon relations of eqs. S3-S5 at fixed (k_b, g) ---------------------------------

    def _cable(self, kb: float, di: float, t0: float) -> tuple[float, float]:
        """(kc_i, T_i) for entry angle ``t0``: eq. S3 solved for kc_i, then eq. S4."""
        m = self.module
        alpha = 0.5 * m.length_mm * kb
        kc = kb * math.sin(alpha - t0) / ((1.0 - kb * di) * math.sin(alpha))
        bracket = (1.0 / kb - di) * 2.0 * math.sin(0.5 * alpha) ** 2 - 2.0 * math.sin(0.5 * (alpha - t0)) ** 2 / kc
        return kc, m.contact_stiffness_n_per_mm2 / kc * bracket

    def _solve_with_slack(self, kb: float, direction: float, slack: int) -> IKSolution | None:
        m = self.module
        alpha = 0.5 * m.length_mm * kb
        b = self._angles - direction
        di = m.tendon_offset_mm * np.cos(b)
        # kc_i > 0 and arcsin's range need alpha - pi/2 <= t0_i < alpha.
        lo, hi = alpha - 0.5 * math.pi + 1e-12, alpha - 1e-12

        def slack_tension(t: float) -> float:
            return self._cable(kb, di[slack], t)[1]

        try:
            t_slack = brentq(slack_tension, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)
        except ValueError:
            return None
        others = [i for i in range(3) if i != slack]

        def moments(t_pair: np.ndarray) -> np.ndarray:
            t0 = np.empty(3)
            t0[slack] = t_slack
            t0[others] = t_pair
            ten = np.array([self._cable(kb, di[i], t0[i])[1] for i in range(3)])
            w = ten * m.tendon_offset_mm * np.cos(t0)
            return np.array([np.sum(w * np.cos(b)) - m.bending_stiffness_n_mm2 * kb, np.sum(w * np.sin(b))])

        with np.errstate(all="ignore"):
            pair, _, ier, _ = fsolve(moments, np.zeros(2), full_output=True, xtol=1e-14)
            residual = moments(pair)
        # fsolve's "converged" (ier 1) only says its steps became small: a stall off a root says it too
        tol = _CONVERGED_RESIDUAL_TOL if ier == 1 else _RESIDUAL_TOL
        if not np.max(np.abs(residual)) < tol * m.bending_stiffness_n_mm2 * kb:
            return None
        t0 = np.empty(3)
        t0[slack] = t_slack
        t0[others] = pair
        if np.any(t0 >= alpha) or np.any(t0 < lo):
            return None
        cables = [self._cable(kb, di[i], t0[i]) for i in range(3)]
        kc = np.array([c[0] for c in cables])
        tensions = np.array([c[1] for c in cables])
        tensions[slack] = 0.0
        lengths = (m.length_mm * kb - 2.0 * t0) / kc
        return IKSolution(lengths, tensions, t0)
