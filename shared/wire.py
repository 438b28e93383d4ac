"""Translations between the core's types (arrays, Plan, StepOutcome) and the wire messages."""

from __future__ import annotations

import numpy as np

from shared.arm.fk import FKBranch
from shared.arm.plant import TipMeasurement
from shared.deepc.plan import Plan
from shared.errors import InputError
from shared.messages import SolveReply, SolveRequest, TipPose, TriggerDecision, Vec3
from shared.trigger.loop import StepOutcome
from shared.validate import finite_array


def vec3(values: np.ndarray) -> Vec3:
    """A (3,) array as a tuple of Python floats (exact)."""
    x, y, z = np.asarray(values, dtype=float).tolist()
    return (x, y, z)


def rows(values: np.ndarray) -> list[Vec3]:
    """A (n, 3) array as rows of Python floats (exact; the message model makes them 3-tuples)."""
    return np.asarray(values, dtype=float).tolist()


def solve_request(u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray, request_id: int,
                  deadline_s: float | None = None) -> SolveRequest:
    """The wire form of one solve call of the loop: u_ini (T_ini, 3) steps, y_ini (T_ini, 3) mm, ref (N, 3) mm,
    and how long the caller waits for the reply (s)."""
    return SolveRequest(request_id=request_id, u_ini_steps=rows(u_ini), y_ini_mm=rows(y_ini), ref_mm=rows(ref),
                        deadline_s=deadline_s)


def request_arrays(request: SolveRequest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u_ini (T_ini, 3) steps, y_ini (T_ini, 3) mm, ref (N, 3) mm) of a request; raises :class:`InputError`
    naming a non-finite or misshapen field (row counts are the solver's to check)."""
    return (finite_array(request.u_ini_steps, "u_ini_steps", (None, 3)),
            finite_array(request.y_ini_mm, "y_ini_mm", (None, 3)),
            finite_array(request.ref_mm, "ref_mm", (None, 3)))


def solve_reply(plan: Plan, request_id: int, solve_time_s: float, solver_id: str) -> SolveReply:
    """The wire form of a plan (u (N, 3) steps, y (N, 3) mm) and its solve time, s."""
    return SolveReply(request_id=request_id, u_steps=rows(plan.u_steps), y_mm=rows(plan.y_mm),
                      active_bounds=plan.active_bounds, backend=plan.backend, iterations=plan.iterations,
                      solve_time_s=solve_time_s, solver_id=solver_id)


def reply_plan(reply: SolveReply, horizon: int, max_abs_steps: float | None = None) -> Plan:
    """The plan of a reply (u (N, 3) steps, y (N, 3) mm), checked to span ``horizon`` = N samples and,
    with ``max_abs_steps``, to stay within the actuator range once rounded to the whole steps the loop applies."""
    u = np.asarray(reply.u_steps, dtype=float).reshape(-1, 3)
    y = np.asarray(reply.y_mm, dtype=float).reshape(-1, 3)
    for name, rows_ in (("u_steps", u), ("y_mm", y)):
        if len(rows_) != horizon:
            raise InputError(name, f"plan of {len(rows_)} rows, expected {horizon} (the horizon N)")
    if max_abs_steps is not None and (worst := float(np.max(np.abs(np.rint(u))))) > max_abs_steps:
        raise InputError("u_steps", f"planned input of {worst:g} steps, outside the actuator range "
                         f"+-{max_abs_steps:g} steps")
    return Plan(u, y, reply.active_bounds, reply.backend, reply.iterations)


def measurement(pose: TipPose) -> TipMeasurement:
    """A tip pose as the loop's measurement (no FK branch: it went through the mocap)."""
    return TipMeasurement(np.array([pose.x_mm, pose.y_mm, pose.z_mm]), fresh=pose.fresh, fk_branch=None)


def branch_name(branch: FKBranch | None) -> str | None:
    """The FK branch as a string for the wire."""
    return None if branch is None else str(branch)


def decision(outcome: StepOutcome, step: int, episode: int, policy: str, ref_mm: np.ndarray) -> TriggerDecision:
    """The decision message of one step of the loop."""
    return TriggerDecision(
        episode=episode, step=step, policy=policy, proposed=outcome.decision.proposed,
        solve=outcome.decision.solve, reason=str(outcome.decision.reason), solve_time_s=outcome.solve_time_s,
        solve_error=outcome.solve_error, buffer_left=outcome.buffer_left, motor_steps=vec3(outcome.command),
        ref_mm=vec3(ref_mm), backend=outcome.plan.backend if outcome.plan is not None else None)
