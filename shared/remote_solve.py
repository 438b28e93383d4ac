"""SVD-DeePC as a request/reply service, both sides, independent of the transport.

:func:`answer` is what a solver replica does with one request; :class:`RemoteSolve` is the
loop's ``solve(u_ini, y_ini, ref) -> Plan`` callable on the agent side, given any ``call`` that
sends a :class:`SolveRequest` and returns the :class:`SolveReply` (or raises).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from shared.codec import MessageError, RemoteError
from shared.deepc.plan import Plan, Solver
from shared.errors import InputError, SolverError
from shared.messages import SolveReply, SolveRequest
from shared.wire import reply_plan, request_arrays, solve_reply, solve_request

WIRE_FIELDS = {"u_ini": "u_ini_steps", "y_ini": "y_ini_mm", "ref": "ref_mm"}  # solver argument -> request field


def answer(solver: Solver, request: SolveRequest, solver_id: str) -> SolveReply:
    """Solve one request; raises :class:`InputError` (bad shapes, names the request's field) or
    :class:`SolverError` (also for a plan that is not finite, which no reply may carry)."""
    u_ini, y_ini, ref = request_arrays(request)
    start = time.perf_counter()
    try:
        plan = solver.solve(u_ini, y_ini, ref)
    except InputError as exc:
        if exc.field not in WIRE_FIELDS:
            raise
        raise InputError(WIRE_FIELDS[exc.field], exc.message) from None
    if not (np.all(np.isfinite(plan.u_steps)) and np.all(np.isfinite(plan.y_mm))):
        # finite inputs so large that the QP overflowed (e.g. 1e308 mm): no plan can go on the wire
        raise SolverError(
            f"{plan.backend} returned a non-finite plan: the request's values are too large to solve with"
        )
    return solve_reply(plan, request.request_id, time.perf_counter() - start, solver_id)


class RemoteSolve:
    """The event-triggered loop's solve callable over a request/reply ``call``.

    Args:
        call: sends the request and returns the reply; raises TimeoutError when nobody answered
            in time, :class:`RemoteError` for an error reply, :class:`MessageError` for a bad reply.
        horizon: N; a reply whose plan has another length is a solver error.
        max_abs_steps: actuator range; a plan with an input beyond it (rounded) is a solver error,
            so a wrong plan keeps the buffer instead of becoming a command the plant rejects.
        deadline_s: how long ``call`` waits for a reply, s; sent with each request so that a replica
            does not work a request its caller has given up on.

    Every failure reaches the loop as :class:`SolverError` or ``TimeoutError``, the two it handles
    by keeping its buffer.
    """

    def __init__(
        self, call: Callable[[SolveRequest], SolveReply], horizon: int, max_abs_steps: float | None = None,
        deadline_s: float | None = None,
    ) -> None:
        self.call = call
        self.deadline_s = deadline_s
        self.horizon = horizon
        self.max_abs_steps = max_abs_steps
        self.requests = 0
        self.last_reply: SolveReply | None = None

    def __call__(self, u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray) -> Plan:
        """Plan for (T_ini, 3) steps, (T_ini, 3) mm and (N, 3) mm; see the class docstring."""
        self.requests += 1
        request = solve_request(u_ini, y_ini, ref, self.requests, self.deadline_s)
        try:
            reply = self.call(request)
        except (RemoteError, MessageError) as exc:
            raise SolverError(str(exc)) from None
        if reply.request_id != request.request_id:
            raise SolverError(f"reply to request {reply.request_id}, expected {request.request_id}")
        try:
            plan = reply_plan(reply, self.horizon, self.max_abs_steps)
        except InputError as exc:
            raise SolverError(f"malformed plan from {reply.solver_id}: {exc}") from None
        self.last_reply = reply
        return plan
