"""Forward kinematics: tendon lengths -> bending angle and direction.

Equations S1-S5 are the static tendon model of Qi et al. (IEEE/ASME T-Mech 2024) that the paper's
simulator uses, numbered as in docs/core.md (the paper's own eqs. 1-6 are the data model).

Three solvers, tried in order, and every answer says which one produced it:

1. ``warm``/``cold``: Newton's method on a reduced form of equations S1-S5 with an analytic
   Jacobian. Substituting kc_i from eq. S5 and T_i from eq. S4 leaves five unknowns: the curvature
   vector (p, q) = k_b (cos g, sin g) and the entry angles t0_i. The residuals are eq. S3 per
   tendon and eqs. S1-S2 rotated into the fixed frame, sum_i T_i d cos(t0_i) (cos a_i, sin a_i) =
   K_b (p, q). The Jacobian has arrow structure (each t0_i meets only its own eq. S3), so a step
   costs a 2x2 Schur solve. Warm starts use the previous solution; cold starts the linear model.
2. ``general``: Powell's hybrid method (MINPACK via SciPy) on all 11 equations from the reference
   implementation's own starting point, at a tight tolerance; slow (milliseconds) but defines the
   branch the reference code follows.
3. ``linear``: when equations S1-S5 have no solution (any pure common mode, [1200, 0, 0], about
   40 % of random triples), the documented fallback L - l_i = L d k_b cos(a_i - g), least squares,
   k_b clipped to [0, 0.5 / cm] (``TendonModel.fallback_max_curvature_per_mm``). It is
   flagged, never silent.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import root

from shared.arm import statics
from shared.arm.params import TendonModel
from shared.arm.reduced_newton import ReducedStatics
from shared.errors import InputError

_MAX_NEWTON_ITERATIONS = 40
# Newton converges quadratically here: once a step moves theta and every t0 by less than this,
# the error left after it is of order its square, far below round-off.
_STEP_TOL_RAD = 1e-9
_GENERAL_RESIDUAL_TOL = 1e-9
_MIN_THETA_RAD = 1e-7  # below this bending angle the equations are numerically singular
_CM_PER_MM = 0.1


class FKBranch(enum.StrEnum):
    """Which solver produced a forward-kinematics answer."""

    WARM = "warm"
    COLD = "cold"
    GENERAL = "general"
    LINEAR = "linear"

    @property
    def solved(self) -> bool:
        """True when equations S1-S5 hold at the answer (not the linear fallback)."""
        return self is not FKBranch.LINEAR


@dataclass(frozen=True, slots=True)
class FKSolution:
    """Bending pose from forward kinematics.

    Attributes:
        theta_rad: bending angle k_b L.
        direction_rad: bending direction g in (-pi, pi].
        branch: solver that produced it.
        iterations: Newton iterations (0 for ``general`` and ``linear``).
        p, q: curvature vector k_b (cos g, sin g) in 1/mm.
        t0: entry angles (rad) of the three tendons, for warm starts; None for ``linear``.
    """

    theta_rad: float
    direction_rad: float
    branch: FKBranch
    iterations: int
    p: float
    q: float
    t0: tuple[float, float, float] | None


class ForwardKinematics:
    """Solver of equations S1-S5 for one module; build once, call :meth:`solve` per sample."""

    def __init__(self, module: TendonModel) -> None:
        self.module = module
        angles = module.tendon_angles_rad
        self._cos_a = tuple(math.cos(a) for a in angles)
        self._sin_a = tuple(math.sin(a) for a in angles)
        self._half_length = 0.5 * module.length_mm
        self._statics = ReducedStatics(module)
        # The linear model's least squares has a closed form: A^T A = (3/2) (L d)^2 I.
        self._lin_scale = 1.0 / (1.5 * module.length_mm * module.tendon_offset_mm)

    # -- public ---------------------------------------------------------------------------------

    def solve(self, lengths_mm: np.ndarray, warm: FKSolution | None = None) -> FKSolution:
        """Pose for tendon lengths ``lengths_mm`` (3,), trying warm Newton, cold Newton, general, linear.

        Raises:
            InputError: not three lengths, or a length is not finite or not positive.
        """
        try:
            first, second, third = lengths_mm
            lengths = (float(first), float(second), float(third))
        except (TypeError, ValueError):
            raise InputError("lengths_mm", f"expected three tendon lengths, got {lengths_mm!r}") from None
        if not all(math.isfinite(v) and v > 0.0 for v in lengths):
            raise InputError("lengths_mm", f"tendon lengths must be finite and positive, got {list(lengths)}")
        if warm is not None and warm.t0 is not None:
            found = self._newton(warm.p, warm.q, list(warm.t0), lengths, FKBranch.WARM)
            if found is not None:
                return found
        p, q = self._linear_pq(lengths)
        found = self._newton(p, q, [0.0, 0.0, 0.0], lengths, FKBranch.COLD)
        if found is not None:
            return found
        found = self.solve_general(np.asarray(lengths))
        if found is not None:
            return found
        return self.solve_linear(np.asarray(lengths))

    def solve_general(self, lengths_mm: np.ndarray, xtol: float = 1e-14) -> FKSolution | None:
        """Powell-hybrid solve of all 11 equations from the reference starting point, or None.

        Solved in cm-scaled unknowns (k_b and kc_i in 1/cm, lengths in cm) like the reference code,
        so that the iterations follow the same path and land on the same solution branch.
        """
        module_cm = _module_in_cm(self.module)
        lengths_cm = np.asarray(lengths_mm, dtype=float) * _CM_PER_MM
        x0 = statics.reference_initial_guess(lengths_cm, module_cm)
        with np.errstate(all="ignore"):
            sol = root(statics.fk_residuals, x0, args=(lengths_cm, module_cm), method="hybr",
                       options={"xtol": xtol})
            residual = statics.fk_residuals(sol.x, lengths_cm, module_cm)
        kb_cm, g, _, t0, kc = statics.split(sol.x)
        if not (np.all(np.isfinite(residual)) and np.max(np.abs(residual)) < _GENERAL_RESIDUAL_TOL):
            return None
        # k_b = 0 is a singular point of equations S3-S4 (1/k_b); a "root" there is spurious.
        if kb_cm * _CM_PER_MM * self.module.length_mm < _MIN_THETA_RAD or np.any(kc <= 0.0):
            return None
        kb, g = float(kb_cm) * _CM_PER_MM, float(g)
        p, q = kb * math.cos(g), kb * math.sin(g)
        return FKSolution(kb * self.module.length_mm, math.atan2(q, p), FKBranch.GENERAL, 0, p, q,
                          (float(t0[0]), float(t0[1]), float(t0[2])))

    def solve_linear(self, lengths_mm: np.ndarray) -> FKSolution:
        """The documented fallback for lengths without a static solution (flagged ``linear``)."""
        p, q = self._linear_pq(tuple(float(v) for v in lengths_mm))
        kb = min(math.hypot(p, q), self.module.fallback_max_curvature_per_mm)
        direction = math.atan2(q, p)
        return FKSolution(kb * self.module.length_mm, direction, FKBranch.LINEAR, 0,
                          kb * math.cos(direction), kb * math.sin(direction), None)

    def full_state(self, solution: FKSolution, lengths_mm: np.ndarray) -> np.ndarray:
        """The 11 unknowns (k_b, g, T, t0, kc) of a Newton or general answer, kc from eq. S5, T from eq. S4."""
        if solution.t0 is None:
            raise ValueError("the linear fallback has no static state")
        m = self.module
        kb = math.hypot(solution.p, solution.q)
        g = math.atan2(solution.q, solution.p)
        t0 = np.asarray(solution.t0)
        kc = (m.length_mm * kb - 2.0 * t0) / np.asarray(lengths_mm, dtype=float)
        alpha = 0.5 * m.length_mm * kb
        di = m.tendon_offset_mm * np.cos(np.asarray(m.tendon_angles_rad) - g)
        bracket = (1.0 / kb - di) * (1.0 - math.cos(alpha)) - (1.0 - np.cos(alpha - t0)) / kc
        return np.concatenate(([kb, g], m.contact_stiffness_n_per_mm2 / kc * bracket, t0, kc))

    # -- internals ------------------------------------------------------------------------------

    def _linear_pq(self, lengths: tuple[float, ...]) -> tuple[float, float]:
        length = self.module.length_mm
        p = sum((length - lengths[i]) * self._cos_a[i] for i in range(3)) * self._lin_scale
        q = sum((length - lengths[i]) * self._sin_a[i] for i in range(3)) * self._lin_scale
        return p, q

    def _newton(
        self, p: float, q: float, t0: list[float], lengths: tuple[float, float, float], branch: FKBranch
    ) -> FKSolution | None:
        """Undamped Newton on the reduced system; None when it leaves the valid region or stalls."""
        half = self._half_length
        length = self.module.length_mm
        for iteration in range(1, _MAX_NEWTON_ITERATIONS + 1):
            step = self._statics.newton_step(p, q, t0, lengths)
            if step is None:
                return None
            dp, dq, dt = step
            p += dp
            q += dq
            t0[0] += dt[0]
            t0[1] += dt[1]
            t0[2] += dt[2]
            biggest = max(abs(dp) * length, abs(dq) * length, abs(dt[0]), abs(dt[1]), abs(dt[2]))
            if biggest < _STEP_TOL_RAD:
                kb = math.hypot(p, q)
                alpha = half * kb
                # kc_i > 0 <=> t0_i < alpha; arcsin's range <=> alpha - t0_i <= pi / 2.
                if kb * length < _MIN_THETA_RAD or any(not (alpha - 0.5 * math.pi < t < alpha) for t in t0):
                    return None
                return FKSolution(kb * length, math.atan2(q, p), branch, iteration, p, q,
                                  (t0[0], t0[1], t0[2]))
            if biggest > 10.0:
                return None
        return None


def _module_in_cm(module: TendonModel) -> TendonModel:
    """The same module with lengths in cm (K_b in N cm^2, K_c in N/cm^2)."""
    return TendonModel(
        length_mm=module.length_mm * _CM_PER_MM,
        tendon_offset_mm=module.tendon_offset_mm * _CM_PER_MM,
        bending_stiffness_n_mm2=module.bending_stiffness_n_mm2 * _CM_PER_MM**2,
        contact_stiffness_n_per_mm2=module.contact_stiffness_n_per_mm2 / _CM_PER_MM**2,
        n_tendons=module.n_tendons,
        fallback_max_curvature_per_mm=module.fallback_max_curvature_per_mm / _CM_PER_MM,
    )
