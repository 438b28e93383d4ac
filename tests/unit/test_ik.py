"""Inverse kinematics against the test vectors and the forward model."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from shared.arm import statics
from shared.arm.fk import ForwardKinematics
from shared.arm.ik import InverseKinematics
from shared.arm.kinematics import steps_from_lengths
from shared.errors import InputError

DATA = Path(__file__).parents[1] / "data"


@pytest.fixture(scope="module")
def ik(params):
    return InverseKinematics(params.module)


def test_ik_test_vectors(ik, params):
    # The vectors carry the reference code's +1e-9/cm epsilon on kc, worth ~1e-3 steps at 5 deg.
    with (DATA / "ik-vectors.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 30
    for row in rows:
        solution = ik.solve(math.radians(float(row["theta_deg"])), math.radians(float(row["direction_deg"])))
        steps = steps_from_lengths(solution.lengths_mm, params.module, params.actuator)
        expected = [float(row[f"u{i}_steps"]) for i in (1, 2, 3)]
        assert steps == pytest.approx(expected, abs=1.5e-3), row


def test_check_value_45_degrees(ik, params):
    solution = ik.solve(math.radians(45.0), 0.0)
    steps = steps_from_lengths(solution.lengths_mm, params.module, params.actuator)
    assert np.rint(steps).tolist() == [1020.0, -500.0, -500.0]
    assert solution.tensions_n[0] > 0 and solution.tensions_n[1:] == pytest.approx([0.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("theta_deg,g_deg", [(45, 0), (12, 77), (58, -140), (30, 200), (3, 10)])
def test_forward_of_inverse_is_identity(ik, params, theta_deg, g_deg):
    theta, g = math.radians(theta_deg), math.radians(g_deg)
    solution = ik.solve(theta, g)
    back = ForwardKinematics(params.module).solve(solution.lengths_mm)
    assert back.theta_rad == pytest.approx(theta, abs=1e-9)
    assert math.remainder(back.direction_rad - g, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_ik_solution_satisfies_equations_1_to_4_with_nonnegative_tensions(ik, params):
    rng = np.random.default_rng(0)
    for _ in range(20):
        theta, g = rng.uniform(0.05, 1.0), rng.uniform(-math.pi, math.pi)
        s = ik.solve(theta, g)
        kb = theta / params.module.length_mm
        kc = (params.module.length_mm * kb - 2 * s.t0_rad) / s.lengths_mm
        residual = statics.equilibrium_residuals(kb, g, s.tensions_n, s.t0_rad, kc, params.module)
        assert np.max(np.abs(residual)) < 1e-8
        assert np.all(s.tensions_n >= -1e-9)
        assert np.sum(s.tensions_n == 0.0) >= 1  # the tendon opposite the bend is slack


def test_straight_pose_and_bad_poses(ik):
    assert ik.solve(0.0, 1.0).lengths_mm == pytest.approx([93.0] * 3)
    for bad in [(-0.1, 0.0), (math.pi, 0.0), (float("nan"), 0.0)]:
        with pytest.raises(InputError):
            ik.solve(*bad)


@pytest.mark.parametrize("theta_rad", [2e-9, 1e-7, 1e-6, 1e-5, 9.9e-5])
@pytest.mark.parametrize("g_deg", [0.0, 77.0, 180.0, 359.9])
def test_near_straight_poses_take_the_first_order_limit(ik, params, theta_rad, g_deg):
    # the exact solve refused these (its moment residuals are round-off, which does not shrink with theta)
    m, g = params.module, math.radians(g_deg)
    s = ik.solve(theta_rad, g)
    drop = m.length_mm * m.tendon_offset_mm * (theta_rad / m.length_mm) * np.cos(np.asarray(m.tendon_angles_rad) - g)
    steps = steps_from_lengths(s.lengths_mm, m, params.actuator)
    assert steps == pytest.approx(drop / params.actuator.mm_per_step, abs=1e-9)
    assert np.all(s.tensions_n >= -1e-12 * np.max(s.tensions_n)) and np.sum(s.tensions_n == 0.0) >= 1


def test_first_order_limit_meets_the_exact_solve(ik, params):
    m, theta = params.module, 1e-4  # the exact solve from here up
    for g in np.linspace(-math.pi, 3 * math.pi, 13):
        exact = steps_from_lengths(ik.solve(theta, g).lengths_mm, m, params.actuator)
        limit = steps_from_lengths(ik.solve(theta * (1 - 1e-12), g).lengths_mm, m, params.actuator)
        assert limit == pytest.approx(exact, abs=1e-7)


def test_a_stalled_fsolve_that_calls_itself_converged_is_no_answer(ik, monkeypatch):
    from shared.arm import ik as ik_module

    def stalled(func, x0, **_kwargs):  # steps became small (ier 1) at a point that is no root
        return np.asarray(x0, dtype=float), {}, 1, "The relative error between two consecutive iterates is small"

    monkeypatch.setattr(ik_module, "fsolve", stalled)
    with pytest.raises(InputError, match="no tendon state realises theta"):
        ik.solve(math.radians(45.0), 0.3)
