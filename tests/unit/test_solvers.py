"""Both QP backends: exactness by objective and KKT conditions, active bounds, bad input."""

import dataclasses
import math

import numpy as np
import pytest

from shared.arm.kinematics import tip_from_pose
from shared.controller import build_controller
from shared.deepc.clarabel_backend import ClarabelSolver
from shared.deepc.fast import FastSolver
from shared.deepc.problem import DeePCProblem
from shared.deepc.solvers import make_solver
from shared.errors import InputError, SolverError
from shared.references import circle

REST_U = np.zeros((20, 3))
REST_Y = np.tile([0.0, 0.0, -93.0], (20, 1))


def _far_target(theta_deg: float) -> np.ndarray:
    return np.tile(tip_from_pose(math.radians(theta_deg), 0.3, 93.0), (25, 1))


def _instances(params):
    after_first = REST_U.copy()
    after_first[-1] = [917, -468, -399]
    y_first = REST_Y.copy()
    y_first[-1] = [31.22, -1.385, -85.57]
    return {
        "start": (REST_U, REST_Y, circle(params)[:25]),
        "second": (after_first, y_first, circle(params)[1:26]),
        "active": (REST_U, REST_Y, _far_target(62.0)),
    }


@pytest.fixture(scope="module")
def reference_solver(controller):
    return ClarabelSolver(controller.problem, tol=1e-12)


@pytest.mark.parametrize("name", ["start", "second", "active"])
def test_fast_matches_tight_clarabel_in_objective_and_kkt(controller, reference_solver, params, name):
    u_ini, y_ini, ref = _instances(params)[name]
    problem = controller.problem
    inst = problem.instance(u_ini, y_ini, ref)
    fast = controller.solver.solve(u_ini, y_ini, ref, want_g=True)
    slow = reference_solver.solve(u_ini, y_ini, ref, want_g=True)
    j_fast, j_slow = problem.cost(fast.g, inst), problem.cost(slow.g, inst)
    assert abs(j_fast - j_slow) / j_slow <= 1e-6 and j_fast <= j_slow * (1 + 1e-12)
    assert problem.feasibility(fast.g, inst) <= 1e-8
    stationarity, wrong_sign = problem.kkt_stationarity(fast.g, inst)
    assert stationarity < 1e-6 and wrong_sign < 1e-9
    # R = 1e-5 leaves the cost flat in u: plans agree to a fraction of a percent of the range
    assert np.max(np.abs(fast.u_steps - slow.u_steps)) / 2400 < 5e-3
    if name == "active":
        assert fast.active_bounds > 0 and np.max(fast.u_steps) == pytest.approx(1200.0, abs=1e-6)
        assert fast.iterations > 0
        # Clarabel at its default tolerance stops just inside the bound: its count finds it all the same
        assert ClarabelSolver(problem).solve(u_ini, y_ini, ref).active_bounds == fast.active_bounds
    else:
        assert fast.active_bounds == 0 and fast.iterations == 0


def test_active_set_warm_start_reuses_the_previous_active_set(controller):
    solver = make_solver("fast", controller.problem)
    first = solver.solve(REST_U, REST_Y, _far_target(62.0))
    again = solver.solve(REST_U, REST_Y, _far_target(61.5))
    assert first.iterations > 0 and again.active_bounds > 0
    assert again.iterations < first.iterations


def test_a_pickled_fast_solver_starts_cold_and_solves_as_a_fresh_one(controller):
    """A copy for another process (a training job's) carries no warm start: DAQP's workspace cannot
    be pickled, and what a copy solves must not depend on what the original solved before."""
    import pickle

    warm = make_solver("fast", controller.problem)
    warm.solve(REST_U, REST_Y, _far_target(62.0))
    copy = pickle.loads(pickle.dumps(warm))
    fresh = make_solver("fast", controller.problem)
    plan, expected = copy.solve(REST_U, REST_Y, _far_target(61.5)), fresh.solve(REST_U, REST_Y, _far_target(61.5))
    assert plan.iterations == expected.iterations > warm.solve(REST_U, REST_Y, _far_target(61.5)).iterations
    assert np.array_equal(plan.u_steps, expected.u_steps)


def test_backends_agree_on_a_small_problem(small_dataset, small_config, params):
    backend = "clarabel"
    ctrl = build_controller(small_dataset, small_config, backend)
    fast = build_controller(small_dataset, small_config, "fast").solver
    u_ini, y_ini = np.zeros((4, 3)), np.tile([0.0, 0.0, -93.0], (4, 1))
    for ref in (circle(params)[:8], _far_target(62.0)[:8]):
        a = ctrl.solver.solve(u_ini, y_ini, ref, want_g=True)
        b = fast.solve(u_ini, y_ini, ref, want_g=True)
        inst = ctrl.problem.instance(u_ini, y_ini, ref)
        ja, jb = ctrl.problem.cost(a.g, inst), ctrl.problem.cost(b.g, inst)
        assert abs(ja - jb) / jb < 1e-6
        assert a.backend == backend


def test_unknown_backend_and_bad_shapes(controller):
    with pytest.raises(InputError, match="unknown solver backend"):
        make_solver("quadprog", controller.problem)
    with pytest.raises(InputError) as info:
        controller.solver.solve(np.zeros((20, 2)), REST_Y, np.zeros((25, 3)))
    assert info.value.field == "u_ini"


def test_a_failed_active_set_set_up_leaves_the_backend_usable(controller):
    # The paper's model truncated to r = 70 (10 free directions beyond the past-input equalities):
    # a large differential u_ini makes the bounds infeasible on the very first bound-constrained
    # solve, where the active-set model is set up.
    model = controller.model
    keep = {name: getattr(model, name)[:, :70] for name in ("up", "uf", "yp", "yf")}
    solver = FastSolver(DeePCProblem(dataclasses.replace(model, **keep)))
    with pytest.raises(SolverError, match="set-up failed"):
        solver.solve(np.tile([1200.0, -1200.0, 0.0], (20, 1)), REST_Y, _far_target(62.0))
    plan = solver.solve(REST_U, REST_Y, _far_target(62.0))  # set up afresh, not a RuntimeError
    assert plan.active_bounds > 0 and plan.iterations > 0


def test_a_lower_input_bound_binds_when_the_target_asks_for_it(controller, reference_solver):
    target = np.tile(tip_from_pose(math.radians(62.0), math.pi, 93.0), (25, 1))  # pulls tendon 1 out
    fast = controller.solver.solve(REST_U, REST_Y, target, want_g=True)
    assert fast.active_bounds > 0 and np.min(fast.u_steps) == pytest.approx(-1200.0, abs=1e-6)
    assert np.max(fast.u_steps) < 1200.0
    inst = controller.problem.instance(REST_U, REST_Y, target)
    assert controller.problem.feasibility(fast.g, inst) <= 1e-8
    slow = reference_solver.solve(REST_U, REST_Y, target, want_g=True)
    assert controller.problem.cost(fast.g, inst) <= controller.problem.cost(slow.g, inst) * (1 + 1e-6)


def test_predicted_outputs_are_in_mm_and_agree_across_backends(controller, reference_solver, params):
    u_ini, y_ini, ref = _instances(params)["start"]
    fast = controller.solver.solve(u_ini, y_ini, ref)
    slow = reference_solver.solve(u_ini, y_ini, ref)
    assert np.max(np.abs(fast.y_mm - slow.y_mm)) < 1e-3
    assert np.max(np.abs(fast.y_mm[2:] - ref[2:])) < 0.5  # Q = 800 keeps the prediction on the circle


def test_plain_lists_are_solved_like_arrays(controller, params):
    u_ini, y_ini, ref = _instances(params)["second"]
    arrays = controller.solver.solve(u_ini, y_ini, ref)
    lists = controller.solver.solve(u_ini.tolist(), y_ini.tolist(), ref.tolist())
    assert np.allclose(lists.u_steps, arrays.u_steps, rtol=0, atol=1e-9)
    assert np.allclose(lists.y_mm, arrays.y_mm, rtol=0, atol=1e-9)


def test_another_backend_shares_the_data_model(controller):
    other = controller.with_backend("clarabel")
    assert other.solver.name == "clarabel" and other.model is controller.model
    assert controller.solver.name == "fast"


def test_an_active_output_bound_holds_in_the_plan(small_dataset, small_config, params):
    """Eq. (7)'s output bounds bind: no other test makes one active."""
    cfg = small_config.model_copy(update={"y_max_mm": (100.0, 100.0, -88.0)})  # the circle sits at z = -83.7
    ctrl = build_controller(small_dataset, cfg, "fast")
    u_ini, y_ini, ref = np.zeros((4, 3)), np.tile([0.0, 0.0, -93.0], (4, 1)), circle(params)[:8]
    fast = ctrl.solver.solve(u_ini, y_ini, ref, want_g=True)
    slow = ClarabelSolver(ctrl.problem, tol=1e-12).solve(u_ini, y_ini, ref, want_g=True)
    inst = ctrl.problem.instance(u_ini, y_ini, ref)
    assert fast.active_bounds > 0 and np.max(fast.y_mm[:, 2]) <= -88.0 + 1e-6
    assert ctrl.problem.feasibility(fast.g, inst) <= 1e-8
    best = ctrl.problem.cost(slow.g, inst)
    assert abs(ctrl.problem.cost(fast.g, inst) - best) <= 1e-6 * best
