"""`etdeepc bench solver`: speed and exactness of the QP backends on the paper-size problem.

Instances come from the real closed loop (periodic DeePC on the circle and the multi-step
reference), and, for the active-set path, from harsher references (large bending, fast circles,
direction reversals) keeping only the solves whose optimum has an active input bound. Each
instance is solved once, in the order the loop met it, as the controller would (the fast
backend starts from the previous instance's active set).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.controller import Controller
from shared.deepc.clarabel_backend import ClarabelSolver
from shared.deepc.plan import Plan
from shared.episode import run_episode
from shared.errors import SolverError
from shared.progress import progress
from shared.references import circle, multistep, tips_from_poses
from shared.trigger.policies import PeriodicPolicy

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Instance:
    """The data of one solve: past inputs (T_ini, 3), past outputs (T_ini, 3), reference window (N, 3)."""

    u_ini: np.ndarray
    y_ini: np.ndarray
    ref: np.ndarray


def record_instances(controller: Controller, reference: np.ndarray, seed: int) -> list[tuple[Instance, Plan]]:
    """Run periodic DeePC on ``reference`` and keep every solve's instance with the fast plan."""
    found: list[tuple[Instance, Plan]] = []

    def recording(u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray) -> Plan:
        plan = controller.solver.solve(u_ini, y_ini, ref)
        found.append((Instance(u_ini.copy(), y_ini.copy(), ref.copy()), plan))
        return plan

    loop = controller.loop()
    loop.solve = recording
    run_episode(SimArm(ArmParams(), seed=seed), loop, PeriodicPolicy(), reference, seed=seed)
    return found


def harsh_references(params: ArmParams, steps: int = 200) -> list[np.ndarray]:
    """References that drive the unconstrained optimum past the +-1200-step bounds."""
    i = np.arange(steps)
    big_circle = tips_from_poses(np.full(steps, math.radians(58.0)), 2 * math.pi * i / 144, params)
    fast_circle = tips_from_poses(np.full(steps, math.radians(50.0)), 2 * math.pi * i / 24, params)
    flip = np.where((i // 12) % 2 == 0, 0.0, math.pi) + math.radians(30.0)
    reversals = tips_from_poses(np.full(steps, math.radians(55.0)), flip, params)
    return [big_circle, fast_circle, reversals]


def time_solve(solver, inst: Instance) -> tuple[float, Plan]:
    """Wall time (s) of one solve as the loop calls it (no g), and its plan."""
    start = time.perf_counter()
    plan = solver.solve(inst.u_ini, inst.y_ini, inst.ref)
    return time.perf_counter() - start, plan


def _stats(times_s: list[float]) -> dict[str, float]:
    us = np.asarray(times_s) * 1e6
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "n": int(len(us))}


def bench_solver(controller: Controller, clarabel_max: int = 60, seeds: tuple[int, ...] = (0, 1)) -> dict:
    """Measure both backends; see the module docstring. Returns the JSON record."""
    params = ArmParams()
    closed: list[tuple[Instance, Plan]] = []
    for reference in (circle(params), multistep(params)):
        for seed in seeds:
            closed += record_instances(controller, reference, seed)
    closed_active = sum(plan.active_bounds > 0 for _, plan in closed) / len(closed)
    active: list[Instance] = []
    for reference in harsh_references(params):
        for seed in seeds:
            active += [inst for inst, plan in record_instances(controller, reference, seed)
                       if plan.active_bounds > 0 and _input_bound_active(plan, controller)]
    fast = controller.solver
    exact = ClarabelSolver(controller.problem, tol=1e-12)
    timing = ClarabelSolver(controller.problem)
    rng = np.random.default_rng(0)
    results: dict[str, dict[str, list[float]]] = {"fast": {"closed": [], "active": []},
                                                  "clarabel": {"closed": [], "active": []}}
    gaps, du, feas, kkt = [], [], [], []
    log.info("timing %d + %d solves of the fast backend, and Clarabel on up to %d of each kind (~0.4 s a solve, "
             "two solves per instance: the timed one and the 1e-12 reference)",
             len(closed), len(active), clarabel_max)
    for kind, instances in (("closed", [i for i, _ in closed]), ("active", active)):
        for inst in progress(instances, desc=f"fast ({kind})", unit="solve"):
            results["fast"][kind].append(time_solve(fast, inst)[0])
        pick = rng.choice(len(instances), size=min(clarabel_max, len(instances)), replace=False)
        for k in progress(pick, desc=f"clarabel ({kind})", unit="solve"):
            inst = instances[k]
            seconds, _ = time_solve(timing, inst)
            results["clarabel"][kind].append(seconds)
            try:
                reference_plan = exact.solve(inst.u_ini, inst.y_ini, inst.ref, want_g=True)
            except SolverError:
                continue
            plan = fast.solve(inst.u_ini, inst.y_ini, inst.ref, want_g=True)
            scaled = controller.problem.instance(inst.u_ini, inst.y_ini, inst.ref)
            j_fast = controller.problem.cost(plan.g, scaled)
            j_ref = controller.problem.cost(reference_plan.g, scaled)
            gaps.append((j_fast - j_ref) / abs(j_ref))
            span = controller.model.config.u_max_steps - controller.model.config.u_min_steps
            du.append(float(np.max(np.abs(plan.u_steps - reference_plan.u_steps))) / span)
            feas.append(controller.problem.feasibility(plan.g, scaled))
            kkt.append(controller.problem.kkt_stationarity(plan.g, scaled))
    backends = {}
    for name, kinds in results.items():
        closed_stats, active_stats = _stats(kinds["closed"]), _stats(kinds["active"]) if kinds["active"] else {}
        backends[name] = {"median_us": closed_stats["median_us"], "p99_us": closed_stats["p99_us"],
                          "active_median_us": active_stats.get("median_us", float("nan")),
                          "active_p99_us": active_stats.get("p99_us", float("nan")),
                          "instances": closed_stats["n"], "active_instances": active_stats.get("n", 0)}
    return {
        "backends": backends,
        "max_rel_cost_gap": float(np.max(gaps)),
        "max_abs_rel_cost_gap": float(np.max(np.abs(gaps))),
        "max_du_frac": float(np.max(du)),
        "max_primal_violation_scaled": float(np.max(feas)),
        "max_kkt_stationarity_rel": float(np.max([k[0] for k in kkt])),
        "max_kkt_dual_sign_violation": float(np.max([k[1] for k in kkt])),
        "active_cases": len(active),
        "closed_loop_active_fraction": closed_active,  # the share of the closed-loop instances with a bound active
        "compared_with_clarabel": len(gaps),
        "problem": {"T": len(controller.dataset.u_steps), "T_ini": controller.model.config.t_ini,
                    "N": controller.model.config.horizon, "r": controller.model.r},
    }


def _input_bound_active(plan: Plan, controller: Controller) -> bool:
    cfg = controller.model.config
    return bool(np.any(plan.u_steps >= cfg.u_max_steps - 1e-6) or np.any(plan.u_steps <= cfg.u_min_steps + 1e-6))
