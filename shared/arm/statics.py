"""The static tendon model of Qi et al. (T-Mech 2024) as used by the paper and its reference implementation.

Unknowns: bending curvature k_b (1/mm), bending direction g (rad) and, per tendon i, the tension
T_i (N), the entry angle t0_i (rad) and the cable-arc curvature kc_i (1/mm). With phi = L k_b,
alpha = phi / 2, b_i = a_i - g and d_i = d cos(b_i):

1. sum_i T_i d cos(t0_i) cos(b_i) = K_b k_b
2. sum_i T_i d cos(t0_i) sin(b_i) = 0
3. t0_i = alpha - arcsin((1 - k_b d_i)(kc_i / k_b) sin(alpha))      (argument clipped to [-1, 1])
4. T_i = (K_c / kc_i) [(1/k_b - d_i)(1 - cos alpha) - (1/kc_i)(1 - cos(alpha - t0_i))]
5. l_i = (L k_b - 2 t0_i) / kc_i

This module states the equations once, vectorised, for the general solvers and the tests; the fast
Newton solver of :mod:`shared.arm.reduced_newton` uses an algebraically equivalent reduced form.
"""

from __future__ import annotations

import numpy as np

from shared.arm.params import TendonModel


def split(x: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
    """Unpack the 11-vector (k_b, g, T_1..3, t0_1..3, kc_1..3)."""
    return x[0], x[1], x[2:5], x[5:8], x[8:11]


def equilibrium_residuals(
    kb: float, g: float, tension: np.ndarray, t0: np.ndarray, kc: np.ndarray, module: TendonModel
) -> np.ndarray:
    """Residuals of equations S1-S4 (8 values): the part shared by forward and inverse kinematics."""
    a = np.asarray(module.tendon_angles_rad)
    d = module.tendon_offset_mm
    length = module.length_mm
    alpha = 0.5 * length * kb
    b = a - g
    di = d * np.cos(b)
    moment = tension * d * np.cos(t0)
    r1 = np.sum(moment * np.cos(b)) - module.bending_stiffness_n_mm2 * kb
    r2 = np.sum(moment * np.sin(b))
    arg = np.clip((1.0 - kb * di) * (kc / kb) * np.sin(alpha), -1.0, 1.0)
    r3 = t0 - (alpha - np.arcsin(arg))
    bracket = (1.0 / kb - di) * (1.0 - np.cos(alpha)) - (1.0 / kc) * (1.0 - np.cos(alpha - t0))
    r4 = tension - (module.contact_stiffness_n_per_mm2 / kc) * bracket
    return np.concatenate(([r1, r2], r3, r4))


def fk_residuals(x: np.ndarray, lengths_mm: np.ndarray, module: TendonModel) -> np.ndarray:
    """Residuals of equations S1-S5 (11 values) for the 11 unknowns at known tendon lengths."""
    kb, g, tension, t0, kc = split(x)
    r5 = lengths_mm - (module.length_mm * kb - 2.0 * t0) / kc
    return np.concatenate((equilibrium_residuals(kb, g, tension, t0, kc, module), r5))


def linear_curvature(lengths_mm: np.ndarray, module: TendonModel) -> tuple[float, float]:
    """Least-squares (p, q) = k_b (cos g, sin g) of the linear model L - l_i = L d k_b cos(a_i - g).

    The common mode of the lengths is invisible to this model (sum_i cos a_i = 0).
    """
    a = np.asarray(module.tendon_angles_rad)
    design = module.length_mm * module.tendon_offset_mm * np.column_stack((np.cos(a), np.sin(a)))
    pq, *_ = np.linalg.lstsq(design, module.length_mm - np.asarray(lengths_mm), rcond=None)
    return float(pq[0]), float(pq[1])


def reference_initial_guess(lengths_mm: np.ndarray, module: TendonModel) -> np.ndarray:
    """Starting point of the reference implementation's FK solve.

    Linear guess for (k_b, g); T_i = 1 N; t0_i = 0; kc_i = k_b / (1 - k_b d_i), the curvature of a
    cable that runs parallel to the backbone.
    """
    p, q = linear_curvature(lengths_mm, module)
    kb, g = float(np.hypot(p, q)), float(np.arctan2(q, p))
    di = module.tendon_offset_mm * np.cos(np.asarray(module.tendon_angles_rad) - g)
    kc = kb / (1.0 - kb * di)
    return np.concatenate(([kb, g], np.ones(3), np.zeros(3), kc))
