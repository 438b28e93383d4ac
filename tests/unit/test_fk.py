"""Forward kinematics: test vectors, the 11 equations, the fast Newton solver and its fallbacks."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from shared.arm import statics
from shared.arm.fk import FKBranch, ForwardKinematics, _module_in_cm
from shared.arm.ik import InverseKinematics
from shared.arm.kinematics import lengths_from_steps, steps_from_lengths, tip_from_pose
from shared.errors import InputError

DATA = Path(__file__).parents[1] / "data"


@pytest.fixture(scope="module")
def fk(params):
    return ForwardKinematics(params.module)


def _rows(name):
    with (DATA / name).open() as handle:
        return list(csv.DictReader(handle))


def _full_state(solution, lengths, module):
    """The 11 unknowns implied by a reduced (p, q, t0) solution, via eqs. S5 and S4."""
    kb = math.hypot(solution.p, solution.q)
    g = math.atan2(solution.q, solution.p)
    t0 = np.array(solution.t0)
    kc = (module.length_mm * kb - 2 * t0) / lengths
    alpha = 0.5 * module.length_mm * kb
    di = module.tendon_offset_mm * np.cos(np.array(module.tendon_angles_rad) - g)
    tension = module.contact_stiffness_n_per_mm2 / kc * (
        (1 / kb - di) * (1 - np.cos(alpha)) - (1 / kc) * (1 - np.cos(alpha - t0)))
    return np.concatenate(([kb, g], tension, t0, kc))


def test_fk_test_vectors(fk, params):
    # The vectors were computed with the reference code's +1e-9 regularising epsilon in its
    # denominators, which moves tips by up to ~7e-6 mm; the exact equations are solved here.
    for row in _rows("fk-vectors.csv"):
        steps = np.array([float(row[f"u{i}_steps"]) for i in (1, 2, 3)])
        solution = fk.solve(lengths_from_steps(steps, params.module, params.actuator))
        assert solution.branch.solved, row
        tip = tip_from_pose(solution.theta_rad, solution.direction_rad, 93.0)
        assert np.allclose(tip, [float(row["x_mm"]), float(row["y_mm"]), float(row["z_mm"])], atol=2e-5), row
        assert math.degrees(solution.theta_rad) == pytest.approx(float(row["theta_deg"]), abs=1e-5)


def test_fast_answer_satisfies_all_eleven_equations(fk, params):
    rng = np.random.default_rng(1)
    ik = InverseKinematics(params.module)
    checked = 0
    for _ in range(40):
        pose = rng.uniform(0.05, math.radians(60)), rng.uniform(-math.pi, math.pi)
        steps = np.rint(steps_from_lengths(ik.solve(*pose).lengths_mm, params.module, params.actuator))
        steps += rng.integers(-40, 41, 3)
        lengths = lengths_from_steps(steps, params.module, params.actuator)
        solution = fk.solve(lengths)
        if not solution.branch.solved:
            continue
        residual = statics.fk_residuals(_full_state(solution, lengths, params.module), lengths, params.module)
        assert np.max(np.abs(residual)) < 1e-9
        checked += 1
    assert checked >= 30  # 38 of the 40 have a static solution


def test_fast_agrees_with_general_solve_on_controller_like_inputs(fk, params):
    rng = np.random.default_rng(2)
    ik = InverseKinematics(params.module)
    compared = 0
    for _ in range(60):
        pose = rng.uniform(0.0, math.radians(60)), rng.uniform(-math.pi, math.pi)
        steps = np.rint(steps_from_lengths(ik.solve(*pose).lengths_mm, params.module, params.actuator)
                        + rng.normal(0, 30, 3))
        lengths = lengths_from_steps(steps, params.module, params.actuator)
        fast, general = fk.solve(lengths), fk.solve_general(lengths)
        if general is None:
            continue
        assert fast.branch.solved
        tips = [np.array(tip_from_pose(s.theta_rad, s.direction_rad, 93.0)) for s in (fast, general)]
        assert np.linalg.norm(tips[0] - tips[1]) < 1e-6
        compared += 1
    assert compared > 40


def test_warm_start_gives_the_cold_answer(fk, params):
    lengths = lengths_from_steps(np.array([1020.0, -500.0, -500.0]), params.module, params.actuator)
    cold = fk.solve(lengths)
    nearby = fk.solve(lengths_from_steps(np.array([1010.0, -495.0, -507.0]), params.module, params.actuator))
    warm = fk.solve(lengths, warm=nearby)
    assert warm.branch is FKBranch.WARM and cold.branch is FKBranch.COLD
    assert warm.theta_rad == pytest.approx(cold.theta_rad, abs=1e-12)
    assert warm.direction_rad == pytest.approx(cold.direction_rad, abs=1e-12)
    assert math.degrees(cold.theta_rad) == pytest.approx(44.9877, abs=1e-3)  # reference: 44.99 deg


@pytest.mark.parametrize("steps", [[100, 100, 100], [-300, -300, -300], [0, 0, 0], [1200, 0, 0]])
def test_inputs_without_a_static_solution_take_the_flagged_linear_fallback(fk, params, steps):
    lengths = lengths_from_steps(np.array(steps, dtype=float), params.module, params.actuator)
    solution = fk.solve(lengths)
    assert solution.branch is FKBranch.LINEAR and not solution.branch.solved
    assert math.isfinite(solution.theta_rad) and math.isfinite(solution.direction_rad)
    if steps[0] == steps[1]:
        assert solution.theta_rad == pytest.approx(0.0, abs=1e-12)  # common mode -> straight pose
    else:
        assert math.degrees(solution.theta_rad) == pytest.approx(36.0, abs=0.5)  # reference: 36 deg


@pytest.mark.parametrize("bad", [[np.nan, 93.0, 93.0], [93.0, np.inf, 93.0], [93.0, 93.0, -1.0], [93.0, 93.0],
                                 [93.0, 93.0, 93.0, 93.0], 93.0, ["a", 93.0, 93.0]])
def test_non_finite_lengths_raise(fk, bad):
    with pytest.raises(InputError, match="lengths_mm"):
        fk.solve(np.array(bad))


def test_mm_and_cm_forms_of_the_equations_agree(params, fk):
    lengths = lengths_from_steps(np.array([900.0, -300.0, -560.0]), params.module, params.actuator)
    solution = fk.solve(lengths)
    x_mm = _full_state(solution, lengths, params.module)
    x_cm = x_mm.copy()
    x_cm[0] *= 10.0  # k_b in 1/cm
    x_cm[8:] *= 10.0  # kc in 1/cm
    res_mm = statics.fk_residuals(x_mm, lengths, params.module)
    res_cm = statics.fk_residuals(x_cm, lengths / 10.0, _module_in_cm(params.module))
    assert np.max(np.abs(res_cm)) < 1e-9 and np.max(np.abs(res_mm)) < 1e-9
    # Away from the solution the residuals must convert with their units: moments N mm -> N cm,
    # angles and tensions unchanged, lengths mm -> cm.
    off_mm = x_mm * (1.0 + 0.01 * np.arange(1, 12))
    off_cm = off_mm.copy()
    off_cm[0] *= 10.0
    off_cm[8:] *= 10.0
    res_mm = statics.fk_residuals(off_mm, lengths, params.module)
    res_cm = statics.fk_residuals(off_cm, lengths / 10.0, _module_in_cm(params.module))
    to_cm = np.concatenate(([0.1, 0.1], np.ones(6), np.full(3, 0.1)))
    assert np.max(np.abs(res_mm)) > 1e-3
    assert np.allclose(res_cm, res_mm * to_cm, rtol=1e-9, atol=1e-12)
    kb_cm = fk.solve_general(lengths)
    assert kb_cm is not None and kb_cm.theta_rad == pytest.approx(solution.theta_rad, abs=1e-10)
