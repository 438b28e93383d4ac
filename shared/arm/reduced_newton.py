"""Newton steps on the reduced form of the static equations (used by :mod:`shared.arm.fk`).

Unknowns: the curvature vector (p, q) = k_b (cos g, sin g) in 1/mm and the entry angles t0_i.
With kc_i = (L k_b - 2 t0_i) / l_i (eq. S5) and T_i from eq. S4, the residuals are

    R_i = t0_i - alpha + arcsin((1 - d c_i) kc_i sin(alpha) / k_b),   c_i = k_b cos(b_i)  (eq. S3)
    M   = sum_i T_i d cos(t0_i) (cos a_i, sin a_i) - K_b (p, q)                            (eqs. S1-S2)

(eqs. S1-S2 rotated by g into the fixed frame). dR_i depends only on (p, q, t0_i), so the Jacobian
is arrow-shaped and the step is a 2x2 Schur-complement solve. Written with scalar floats: for three
tendons this is several times faster than NumPy.
"""

from __future__ import annotations

import math

from shared.arm.params import TendonModel


class ReducedStatics:
    """Residuals, analytic Jacobian and Newton step of the reduced system for one module."""

    def __init__(self, module: TendonModel) -> None:
        angles = module.tendon_angles_rad
        self._tendons = tuple((math.cos(a), math.sin(a)) for a in angles)
        self._half_length = 0.5 * module.length_mm
        self._d = module.tendon_offset_mm
        self._k_bend = module.bending_stiffness_n_mm2
        self._k_contact = module.contact_stiffness_n_per_mm2

    def newton_step(
        self, p: float, q: float, t0: list[float], lengths: tuple[float, float, float]
    ) -> tuple[float, float, tuple[float, float, float]] | None:
        """One Newton step (dp, dq, dt0) of the reduced system, or None outside its domain."""
        half = self._half_length
        d = self._d
        k_bend = self._k_bend
        k_contact = self._k_contact
        sin, sqrt = math.sin, math.sqrt
        kb = math.hypot(p, q)
        if kb < 1e-12:
            return None
        alpha = half * kb
        sin_a = sin(alpha)
        cos_a = math.cos(alpha)
        vers_a = 2.0 * sin(0.5 * alpha) ** 2  # 1 - cos(alpha), without cancellation
        inv_kb = 1.0 / kb
        s_fun = sin_a * inv_kb  # sin(alpha) / k_b
        c_fun = vers_a * inv_kb  # (1 - cos alpha) / k_b
        s_der = (half * cos_a * kb - sin_a) * inv_kb * inv_kb
        c_der = (half * sin_a * kb - vers_a) * inv_kb * inv_kb
        kb_p = p * inv_kb
        kb_q = q * inv_kb
        # Moment residual and its partials (the "spine" of the arrow-shaped Jacobian).
        m1 = -k_bend * p
        m2 = -k_bend * q
        m1p, m1q, m2p, m2q = -k_bend, 0.0, 0.0, -k_bend
        rhs1 = rhs2 = 0.0  # accumulate Schur-complement right-hand side and matrix
        s11, s12, s21, s22 = 0.0, 0.0, 0.0, 0.0
        rows = []
        for (ca, sa), li, t in zip(self._tendons, lengths, t0, strict=True):
            c = p * ca + q * sa  # k_b cos(b_i)
            kc = (2.0 * half * kb - 2.0 * t) / li
            if kc <= 0.0:
                return None
            kc_k = 2.0 * half / li
            kc_t = -2.0 / li
            om = 1.0 - d * c
            s = om * kc * s_fun
            if not -1.0 < s < 1.0:
                return None
            dasin = 1.0 / sqrt(1.0 - s * s)
            # eq. S3 residual R_i = t0_i - alpha + asin(s_i) and partials
            r = t - alpha + math.asin(s)
            r_t = 1.0 + dasin * om * s_fun * kc_t
            r_k = -half + dasin * om * (kc_k * s_fun + kc * s_der)
            r_c = -dasin * d * kc * s_fun
            r_p = r_k * kb_p + r_c * ca
            r_q = r_k * kb_q + r_c * sa
            # eq. S4 tension T_i and partials
            e = alpha - t
            vers_e = 2.0 * sin(0.5 * e) ** 2
            sin_e = sin(e)
            inv_kc = 1.0 / kc
            inv_kc2 = inv_kc * inv_kc
            tension = k_contact * (om * c_fun * inv_kc - vers_e * inv_kc2)
            ten_k = k_contact * (
                om * (c_der * inv_kc - c_fun * kc_k * inv_kc2) - sin_e * half * inv_kc2
                + 2.0 * vers_e * kc_k * inv_kc2 * inv_kc
            )
            ten_c = -k_contact * d * c_fun * inv_kc
            ten_t = k_contact * (
                -om * c_fun * kc_t * inv_kc2 + sin_e * inv_kc2 + 2.0 * vers_e * kc_t * inv_kc2 * inv_kc
            )
            cos_t = math.cos(t)
            w = tension * d * cos_t
            w_k = d * cos_t * ten_k
            w_c = d * cos_t * ten_c
            w_t = d * cos_t * ten_t - tension * d * sin(t)
            w_p = w_k * kb_p + w_c * ca
            w_q = w_k * kb_q + w_c * sa
            m1 += w * ca
            m2 += w * sa
            m1p += w_p * ca
            m1q += w_q * ca
            m2p += w_p * sa
            m2q += w_q * sa
            # Eliminate dt_i = -(r + r_p dp + r_q dq) / r_t from the moment rows.
            if r_t == 0.0:
                return None
            f1 = w_t * ca / r_t
            f2 = w_t * sa / r_t
            s11 += f1 * r_p
            s12 += f1 * r_q
            s21 += f2 * r_p
            s22 += f2 * r_q
            rhs1 += f1 * r
            rhs2 += f2 * r
            rows.append((r, r_p, r_q, r_t))
        a11, a12, a21, a22 = m1p - s11, m1q - s12, m2p - s21, m2q - s22
        b1, b2 = -m1 + rhs1, -m2 + rhs2
        det = a11 * a22 - a12 * a21
        if det == 0.0 or not math.isfinite(det):
            return None
        dp = (b1 * a22 - a12 * b2) / det
        dq = (a11 * b2 - a21 * b1) / det
        dt = tuple(-(r + r_p * dp + r_q * dq) / r_t for r, r_p, r_q, r_t in rows)
        return dp, dq, dt  # type: ignore[return-value]
