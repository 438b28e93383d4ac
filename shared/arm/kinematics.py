"""Constant-curvature tip geometry and the actuator mapping (pulley and micro-steps of the reference set-up).

The arm hangs down: the straight pose puts the tip at (0, 0, -L). A pose is the bending angle
theta = k_b L (rad) and the bending direction g (rad).
"""

from __future__ import annotations

import math

import numpy as np

from shared.arm.params import Actuator, ArmParams, TendonModel
from shared.errors import InputError


def tip_from_pose(theta_rad: float, direction_rad: float, length_mm: float) -> tuple[float, float, float]:
    """Tip position (x, y, z) in mm of a constant-curvature arc of length ``length_mm``.

    x = (L/theta)(1 - cos theta) cos g, y = (L/theta)(1 - cos theta) sin g, z = -(L/theta) sin theta,
    evaluated in a form that stays exact as theta -> 0.
    """
    half = 0.5 * theta_rad
    # (1 - cos t)/t = 2 sin^2(t/2)/t and sin(t)/t, both with their t -> 0 limits.
    if abs(theta_rad) < 1e-8:
        radial = length_mm * half
        axial = length_mm * (1.0 - theta_rad * theta_rad / 6.0)
    else:
        radial = length_mm * 2.0 * math.sin(half) ** 2 / theta_rad
        axial = length_mm * math.sin(theta_rad) / theta_rad
    return radial * math.cos(direction_rad), radial * math.sin(direction_rad), -axial


def pose_from_tip(x_mm: float, y_mm: float, z_mm: float) -> tuple[float, float]:
    """Bending angle and direction (rad) of the arc through the tip: the inverse of :func:`tip_from_pose`.

    g = atan2(y, x), theta = 2 atan2(sqrt(x^2 + y^2), -z). Exact for points on the tip surface.
    """
    return 2.0 * math.atan2(math.hypot(x_mm, y_mm), -z_mm), math.atan2(y_mm, x_mm)


def check_steps(steps: object, actuator: Actuator, field: str = "steps") -> np.ndarray:
    """Validate a motor command: shape (3,), finite, within +-``actuator.max_abs_steps``."""
    try:
        arr = np.asarray(steps, dtype=float) if not isinstance(steps, np.ndarray) else steps.astype(float)
    except (TypeError, ValueError) as exc:
        raise InputError(field, f"not 3 numbers ({exc})") from None
    if arr.shape != (3,):
        raise InputError(field, f"expected 3 step counts, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(field, f"non-finite step count in {arr.tolist()}")
    if np.any(np.abs(arr) > actuator.max_abs_steps):
        raise InputError(field, f"{arr.tolist()} outside the actuator range +-{actuator.max_abs_steps} steps")
    return arr


def lengths_from_steps(steps: np.ndarray, module: TendonModel, actuator: Actuator) -> np.ndarray:
    """Tendon lengths (mm), l_i = L - u_i * mm_per_step, clipped to [min_length_frac L, max_length_frac L]
    of ``actuator`` (0.70 L and 1.15 L).

    Args:
        steps: (3,) absolute motor positions; positive steps shorten a tendon.
    """
    length = module.length_mm
    raw = length - steps * actuator.mm_per_step
    return np.clip(raw, actuator.min_length_frac * length, actuator.max_length_frac * length)


def steps_from_lengths(lengths_mm: np.ndarray, module: TendonModel, actuator: Actuator) -> np.ndarray:
    """Unrounded motor positions (steps) that give ``lengths_mm``: the inverse of the unclipped map."""
    return (module.length_mm - np.asarray(lengths_mm, dtype=float)) / actuator.mm_per_step


def workspace_distance(point_mm: np.ndarray, params: ArmParams) -> tuple[float, float]:
    """Distance (mm) of a point from the reachable tip surface and the bending angle there (rad).

    The tip surface is two-dimensional (theta, g); a reference point is reachable when it lies on it
    within ``params.workspace_tol_mm`` and theta <= ``params.max_bending_rad``.
    """
    theta, direction = pose_from_tip(*point_mm)
    tip = tip_from_pose(theta, direction, params.module.length_mm)
    return float(np.linalg.norm(np.asarray(tip) - point_mm)), theta
