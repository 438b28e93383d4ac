"""Reference trajectories (those of the paper and its reference implementation), all as (steps, 3) tip positions in mm.

Poses are given as (bending angle, direction) and mapped through the constant-curvature tip
geometry; a reference never goes through the tendon statics.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from shared.arm.kinematics import tip_from_pose, workspace_distance
from shared.arm.params import ArmParams
from shared.errors import InputError
from shared.limits import MAX_EPISODE_STEPS
from shared.validate import finite_array

CIRCLE_PERIOD = 144
EPISODE_STEPS = 200

# Unseen multi-step trajectory: (bending angle deg, direction deg) held for 40 steps each.
MULTISTEP_DEG = ((15.0, 20.0), (30.0, 40.0), (45.0, 60.0), (30.0, 40.0), (15.0, 20.0))
MULTISTEP_HOLD = 40

# Ramp-and-hold excitation for the data set: (time s, value deg) breakpoints, 0-300 s at 4 Hz.
RAMP_HOLD_THETA_DEG = (
    (0, 0), (15, 40), (30, 40), (38, 55), (55, 55), (63, 45), (78, 45), (85, 35), (102, 35), (110, 10),
    (120, 10), (140, 47), (151, 47), (160, 33), (170, 33), (185, 62), (200, 62), (210, 42), (225, 42),
    (235, 15), (250, 15), (265, 75), (277, 75), (290, 28), (300, 28),
)
RAMP_HOLD_DIRECTION_DEG = (
    (0, 0), (30, 320), (40, 320), (50, 180), (60, 180), (75, 240), (85, 240), (102, 80), (110, 80),
    (150, 355), (155, 355), (160, 360), (165, 360), (175, 350), (185, 350), (235, 0), (240, 0),
    (265, 260), (272, 260), (282, 180), (287, 180), (297, 230), (300, 230),
)
RAMP_HOLD_DURATION_S = 300.0
RAMP_HOLD_RATE_HZ = 4.0


def tips_from_poses(theta_rad: np.ndarray, direction_rad: np.ndarray, params: ArmParams) -> np.ndarray:
    """(n, 3) tip positions (mm) of n poses."""
    length = params.module.length_mm
    return np.array([tip_from_pose(t, g, length) for t, g in zip(theta_rad, direction_rad, strict=True)])


def _check_length(steps: int) -> None:
    if steps < 1:
        raise InputError("steps", f"a reference needs at least one sample, got {steps}")
    if steps > MAX_EPISODE_STEPS:
        raise InputError("steps", f"at most {MAX_EPISODE_STEPS} samples, got {steps}")


def circle(params: ArmParams, steps: int = EPISODE_STEPS, theta_rad: float = math.pi / 4,
           period: int = CIRCLE_PERIOD) -> np.ndarray:
    """The paper's circle: theta = pi/4, g_i = 2 pi i / 144, tiled to ``steps`` samples.

    Radius 34.68 mm at z = -83.73 mm; the arm starts straight, so every episode opens with a transient.
    """
    _check_length(steps)
    if period < 1:
        raise InputError("period", f"must be at least 1 sample, got {period}")
    i = np.arange(steps) % period
    return tips_from_poses(np.full(steps, theta_rad), 2.0 * math.pi * i / period, params)


def multistep(params: ArmParams, steps: int = EPISODE_STEPS) -> np.ndarray:
    """The unseen multi-step trajectory of the paper's Fig. 4: five 40-step holds in (theta, g)."""
    _check_length(steps)
    segment = np.minimum(np.arange(steps) // MULTISTEP_HOLD, len(MULTISTEP_DEG) - 1)
    poses = np.radians(np.asarray(MULTISTEP_DEG))[segment]
    return tips_from_poses(poses[:, 0], poses[:, 1], params)


def ramp_and_hold_poses() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Data-collection poses: times (s), bending angle and direction (rad), 1200 samples at 4 Hz.

    The breakpoints are interpolated linearly on 0..300 s (1201 points) and the first point dropped.
    """
    n = int(RAMP_HOLD_DURATION_S * RAMP_HOLD_RATE_HZ) + 1
    t = np.linspace(0.0, RAMP_HOLD_DURATION_S, n)
    theta = np.interp(t, *np.asarray(RAMP_HOLD_THETA_DEG, dtype=float).T)
    direction = np.interp(t, *np.asarray(RAMP_HOLD_DIRECTION_DEG, dtype=float).T)
    return t[1:], np.radians(theta[1:]), np.radians(direction[1:])


def check_workspace(reference: np.ndarray, params: ArmParams, field: str = "reference",
                    where: Callable[[int], str] | None = None) -> np.ndarray:
    """Raise :class:`InputError` naming the first row that lies off the reachable tip surface
    (as ``where(row)``, by default ``"<field> row <row>"``).

    Returns the reference as a float array (steps, 3) mm.
    """
    reference = finite_array(reference, field, (None, 3))
    if len(reference) == 0:
        raise InputError(field, "no rows")
    for row, point in enumerate(reference):
        with np.errstate(over="ignore", invalid="ignore"):  # a point light-years away is simply off the surface
            distance, theta = workspace_distance(point, params)
        if not distance <= params.workspace_tol_mm or theta > params.max_bending_rad:
            raise InputError(
                where(row) if where else f"{field} row {row}",
                f"{point.round(3).tolist()} mm is outside the workspace "
                f"(bending {math.degrees(theta):.1f} deg, max {math.degrees(params.max_bending_rad):.0f}; "
                f"{distance:.2f} mm off the tip surface, tolerance {params.workspace_tol_mm})",
            )
    return reference


def preview(reference: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """Reference window r_t .. r_{t+N-1} (horizon, 3), padded with the last sample at the end."""
    idx = np.minimum(np.arange(t, t + horizon), len(reference) - 1)
    return reference[idx]
