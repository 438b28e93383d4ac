"""Hankel matrices, persistency of excitation, SVD reduction and the scaled QP cost."""

import numpy as np
import pytest

from shared.deepc.config import DeePCConfig
from shared.deepc.hankel import block_hankel, excitation_report
from shared.deepc.model import build_model, choose_rank
from shared.deepc.problem import DeePCProblem
from shared.errors import InputError


def test_block_hankel_matches_the_definition():
    rng = np.random.default_rng(0)
    signal = rng.normal(size=(30, 3))
    depth = 5
    hankel = block_hankel(signal, depth)
    assert hankel.shape == (15, 26)
    for j in range(26):
        assert np.array_equal(hankel[:, j], signal[j:j + depth].ravel())


def test_excitation_report(dataset):
    report = excitation_report(dataset.u_steps, 65)
    assert report.persistently_exciting and report.rank == 195
    constant = np.ones((200, 3))
    assert not excitation_report(constant, 10).persistently_exciting


def test_paper_model_rank_and_reduction(dataset):
    model = build_model(dataset.u_steps, dataset.y_mm, DeePCConfig())
    assert model.rank == 270 and model.r == 270  # the paper's r = 600 cannot exceed 270
    assert model.singular_values[0] == pytest.approx(2e5, rel=0.05)
    stacked = np.vstack((block_hankel(dataset.u_steps, 45), block_hankel(dataset.y_mm, 45)))
    _, _, vt = np.linalg.svd(stacked, full_matrices=False)
    expected = stacked @ vt[:270].T  # H V_1
    got = np.vstack((model.up * 1200, model.uf * 1200, model.yp * 100, model.yf * 100))
    assert np.allclose(got, expected, atol=1e-6 * np.abs(expected).max())


def test_rank_choices(dataset):
    assert build_model(dataset.u_steps, dataset.y_mm, DeePCConfig(rank=150)).r == 150
    assert build_model(dataset.u_steps, dataset.y_mm, DeePCConfig(energy_fraction=0.999999)).r < 270
    with pytest.raises(InputError, match="exceeds the numerical rank 270") as info:
        build_model(dataset.u_steps, dataset.y_mm, DeePCConfig(rank=600))
    assert info.value.field == "rank"
    with pytest.raises(ValueError, match="rank"):
        DeePCConfig(rank=0)


@pytest.mark.parametrize(("config", "field"), [(DeePCConfig(rank=60), "rank"),
                                               (DeePCConfig(energy_fraction=0.9999), "energy_fraction")])
def test_rank_leaving_the_plan_no_freedom_is_refused(dataset, config, field):
    # U_p g = u_ini are m T_ini = 60 equalities: with r <= 60 they fix g_bar
    with pytest.raises(InputError, match="must exceed the 60 past-input equalities") as info:
        build_model(dataset.u_steps, dataset.y_mm, config)
    assert info.value.field == field
    assert build_model(dataset.u_steps, dataset.y_mm, DeePCConfig(rank=61)).r == 61


def test_scaled_cost_equals_the_physical_cost_of_eq7(controller):
    """J evaluated in scaled units equals eq. (7) written out in steps and mm."""
    model, problem, cfg = controller.model, controller.problem, controller.model.config
    rng = np.random.default_rng(3)
    g = rng.normal(size=model.r) * 1e-3
    u_ini, y_ini, ref = rng.normal(0, 300, (20, 3)), rng.normal(-40, 20, (20, 3)), rng.normal(-40, 20, (25, 3))
    inst = problem.instance(u_ini, y_ini, ref)
    u_f, y_f, y_p = model.uf @ g * 1200, model.yf @ g * 100, model.yp @ g * 100
    physical = (cfg.q_weight * np.sum((y_f - ref.ravel()) ** 2) + cfg.r_weight * np.sum(u_f**2)
                + cfg.lambda_y * np.sum((y_p - y_ini.ravel()) ** 2) + cfg.lambda_g * np.sum(g**2))
    assert problem.cost(g, inst) == pytest.approx(physical, rel=1e-12)


@pytest.mark.parametrize("field,args", [
    ("u_ini", (np.zeros((19, 3)), np.zeros((20, 3)), np.zeros((25, 3)))),
    ("y_ini", (np.zeros((20, 3)), np.full((20, 3), np.nan), np.zeros((25, 3)))),
    ("ref", (np.zeros((20, 3)), np.zeros((20, 3)), np.zeros((25, 2)))),
    ("ref", (np.zeros((20, 3)), np.zeros((20, 3)), np.full((25, 3), np.inf))),
])
def test_bad_instances_name_the_field(controller, field, args):
    problem = DeePCProblem(controller.model)
    with pytest.raises(InputError) as info:
        problem.instance(*args)
    assert info.value.field == field


@pytest.mark.parametrize("dead", [[0, 1, 2], [1]])
def test_inputs_that_do_not_excite_the_past_window_are_refused(dataset, dead):
    u = dataset.u_steps.copy()
    u[:, dead] = 0.0
    with pytest.raises(InputError, match="past-input directions") as info:
        build_model(u, dataset.y_mm, DeePCConfig())
    assert info.value.field == "u_data"


def test_data_must_be_finite_numbers(dataset):
    y = dataset.y_mm.copy()
    y[7, 1] = np.nan
    with pytest.raises(InputError, match="y_data"):
        build_model(dataset.u_steps, y, DeePCConfig())
    model = build_model(dataset.u_steps.tolist(), dataset.y_mm.tolist(), DeePCConfig(rank=100))  # lists are arrays
    assert model.r == 100


def test_energy_fraction_keeps_the_fewest_directions_that_hold_it():
    sv = np.array([3.0, 2.0, 1.0, 1.0])  # cumulative energy 9/15, 13/15, 14/15, 1
    for fraction, r in ((0.5, 1), (0.6, 1), (0.85, 2), (0.9, 3), (0.95, 4), (1.0, 4)):
        assert choose_rank(sv, 4, DeePCConfig(energy_fraction=fraction), 0) == r


def test_an_explicit_rank_up_to_the_numerical_rank_is_kept():
    sv = np.array([3.0, 2.0, 1.0, 1.0])
    assert choose_rank(sv, 4, DeePCConfig(rank=4), 2) == 4
    with pytest.raises(InputError, match="exceeds the numerical rank 4"):
        choose_rank(sv, 4, DeePCConfig(rank=5), 2)


def test_too_few_samples_are_not_persistently_exciting():
    u = np.random.default_rng(0).normal(size=(50, 3))  # a depth-30 Hankel has 90 rows but 21 columns
    assert not excitation_report(u, 30).persistently_exciting
