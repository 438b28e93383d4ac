"""`etdeepc bench arm`: speed and accuracy of the fast forward kinematics.

* Speed over the commands the controller really sends (periodic DeePC on the circle and the
  multi-step reference), solved in sequence with warm starts as the twin does, and cold.
* Accuracy against the general 11-equation solve (Powell hybrid, xtol 1e-14) on inputs of the
  kind the controller produces: inverse kinematics of random workspace poses, rounded to whole
  steps, and random perturbations of them.
* How often each branch is taken on uniformly random triples in the +-1200-step box.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np

from shared.arm import statics
from shared.arm.fk import FKBranch, ForwardKinematics
from shared.arm.ik import InverseKinematics
from shared.arm.kinematics import lengths_from_steps, steps_from_lengths, tip_from_pose
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.controller import Controller
from shared.episode import run_episode
from shared.progress import progress
from shared.references import circle, multistep
from shared.trigger.policies import PeriodicPolicy


def controller_commands(controller: Controller, params: ArmParams) -> np.ndarray:
    """(n, 3) step commands of periodic DeePC episodes on the circle and the multi-step reference."""
    commands = []
    for reference in (circle(params), multistep(params)):
        log = run_episode(SimArm(params, seed=0), controller.loop(), PeriodicPolicy(), reference)
        commands += log.commands
    return np.array(commands)


def _tip(solution, length: float) -> np.ndarray:
    return np.array(tip_from_pose(solution.theta_rad, solution.direction_rad, length))


def bench_arm(controller: Controller, poses: int = 4000, random_triples: int = 4000, seed: int = 0) -> dict:
    """Run the three measurements of the module docstring; returns the JSON record."""
    params = ArmParams()
    module, actuator = params.module, params.actuator
    fk, ik = ForwardKinematics(module), InverseKinematics(module)
    # 1. speed on the controller's own command sequence
    sequence = [lengths_from_steps(u, module, actuator) for u in controller_commands(controller, params)]
    warm_times, cold_times, warm = [], [], None
    for lengths in sequence:
        start = time.perf_counter()
        solution = fk.solve(lengths, warm=warm)
        warm_times.append(time.perf_counter() - start)
        warm = solution if solution.branch.solved else warm
        start = time.perf_counter()
        fk.solve(lengths)
        cold_times.append(time.perf_counter() - start)
    # 2. accuracy on controller-like inputs
    rng = np.random.default_rng(seed)
    base = []
    for _ in progress(range(poses), desc="inverse kinematics", unit="pose"):
        theta, direction = rng.uniform(0.0, math.radians(60.0)), rng.uniform(-math.pi, math.pi)
        base.append(steps_from_lengths(ik.solve(theta, direction).lengths_mm, module, actuator))
    base = np.array(base)
    variants = {"ik_rounded": np.rint(base), "ik_plus_normal_30": np.rint(base + rng.normal(0, 30, base.shape)),
                "ik_plus_uniform_150": np.rint(base + rng.uniform(-150, 150, base.shape))}
    errors, fast_only, both_fail, mismatched = [], 0, 0, 0
    fast_only_residual = 0.0
    branches: collections.Counter[str] = collections.Counter()
    for steps in progress(np.vstack(list(variants.values())), desc="FK vs general solve", unit="input"):
        lengths = lengths_from_steps(steps, module, actuator)
        fast = fk.solve(lengths)
        general = fk.solve_general(lengths)
        branches[str(fast.branch)] += 1
        if general is None:
            fast_only += fast.branch.solved
            both_fail += not fast.branch.solved
            if fast.branch.solved:  # no reference answer: check all 11 equations at the fast one
                residual = statics.fk_residuals(fk.full_state(fast, lengths), lengths, module)
                fast_only_residual = max(fast_only_residual, float(np.max(np.abs(residual))))
            continue
        if not fast.branch.solved:
            mismatched += 1
            continue
        errors.append(float(np.linalg.norm(_tip(fast, module.length_mm) - _tip(general, module.length_mm))))
    # 3. branch frequencies on uniformly random triples
    uniform: collections.Counter[str] = collections.Counter()
    for steps in progress(rng.integers(-1200, 1201, size=(random_triples, 3)), desc="random triples", unit="input"):
        uniform[str(fk.solve(lengths_from_steps(steps.astype(float), module, actuator)).branch)] += 1
    warm_us, cold_us = np.array(warm_times) * 1e6, np.array(cold_times) * 1e6
    return {
        "fk_median_us": float(np.median(warm_us)),
        "fk_p99_us": float(np.percentile(warm_us, 99)),
        "max_tip_error_mm": float(np.max(errors)),
        "fk_cold_median_us": float(np.median(cold_us)),
        "fk_cold_p99_us": float(np.percentile(cold_us, 99)),
        "sequence_inputs": len(sequence),
        "accuracy_inputs": int(sum(len(v) for v in variants.values())),
        "accuracy_compared": len(errors),
        "accuracy_fast_solved_general_failed": fast_only,
        "accuracy_fast_only_max_residual": fast_only_residual,
        "accuracy_no_solution_either": both_fail,
        "accuracy_fast_fell_back_general_solved": mismatched,
        "accuracy_branches": dict(branches),
        "random_triples": random_triples,
        "random_branch_fraction": {k: v / random_triples for k, v in uniform.items()},
        "random_fallback_fraction": uniform[str(FKBranch.LINEAR)] / random_triples,
    }
