"""The solver service: exact plans, typed error replies, several replicas on one key."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.solver.service import SolverSettings
from services.solver.service import run as run_solver
from shared.codec import RemoteError
from shared.messages import SolveReply, SolveRequest
from shared.references import circle, preview
from shared.topics import SOLVE
from shared.wire import solve_request
from tests.integration.conftest import settings_for


def instance(params, t: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)), preview(circle(params), t, 25)


@pytest.fixture
def solver(services, bus, bus_config, dataset_file):
    services(run_solver, settings_for(SolverSettings, bus_config, dataset=dataset_file, replica="solver-a"))
    bus.wait_alive(["solver"], 30)
    return bus.client(SOLVE, 5)


def test_reply_is_the_in_process_plan(solver, controller, params):
    u_ini, y_ini, ref = instance(params)
    reply = solver.call(solve_request(u_ini, y_ini, ref, request_id=42))
    plan = controller.solver.solve(u_ini, y_ini, ref)
    assert np.array_equal(reply.u_steps, plan.u_steps) and np.array_equal(reply.y_mm, plan.y_mm)
    assert (reply.request_id, reply.backend, reply.solver_id) == (42, "fast", "solver-a")
    assert 0 < reply.solve_time_s < 0.5


def test_wrong_shapes_get_an_input_error_naming_the_field_and_the_solver_keeps_serving(solver, params):
    u_ini, y_ini, ref = instance(params)
    with pytest.raises(RemoteError) as info:
        solver.call(solve_request(u_ini[:5], y_ini, ref, request_id=1))
    assert info.value.reply.kind == "input" and info.value.reply.field == "u_ini"
    with pytest.raises(RemoteError) as info:
        solver.call(SolveRequest(u_ini_steps=[], y_ini_mm=[], ref_mm=[]))
    assert info.value.reply.kind == "input"
    assert solver.call(solve_request(u_ini, y_ini, ref, request_id=2)).request_id == 2


def test_two_replicas_serve_one_key(services, solver, bus, bus_config, dataset_file, params):
    b = services(run_solver, settings_for(SolverSettings, bus_config, dataset=dataset_file, replica="solver-b"))
    u_ini, y_ini, ref = instance(params)
    request = solve_request(u_ini, y_ini, ref, request_id=5)
    everyone = bus.client(SOLVE, 5, every_replica=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # replica b builds its controller, then declares its queryable
        names = sorted(r.solver_id for r in everyone.call_all(request))
        if names == ["solver-a", "solver-b"]:
            break
        time.sleep(0.05)
    assert names == ["solver-a", "solver-b"]
    replies = everyone.call_all(request)
    assert np.array_equal(replies[0].u_steps, replies[1].u_steps)  # stateless: same data, same answer
    b.stop()
    assert solver.call(request).solver_id == "solver-a"  # the other replica keeps the key served


def test_the_first_replica_to_answer_wins(bus, params):
    """A slow replica on the key does not hold back the fast one's reply."""
    u_ini, y_ini, ref = instance(params)
    stop = threading.Event()

    def replica(name: str, delay_s: float) -> threading.Thread:
        server = bus.serve(SOLVE)

        def answer() -> None:
            while not stop.is_set():
                if (request := server.next(0.05)) is not None:
                    time.sleep(delay_s)
                    request.reply(SolveReply(request_id=request.message.request_id, u_steps=ref.tolist(),
                                             y_mm=ref.tolist(), active_bounds=0, backend="stub", iterations=0,
                                             solve_time_s=delay_s, solver_id=name))
        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        return thread

    threads = [replica("slow", 1.5), replica("fast", 0.0)]
    client = bus.client(SOLVE, 3)
    assert client.wait_for_server(5)
    try:
        for k in range(2):
            start = time.monotonic()
            reply = client.call(solve_request(u_ini, y_ini, ref, request_id=k))
            assert reply.solver_id == "fast" and time.monotonic() - start < 1.0
    finally:
        stop.set()
        for thread in threads:
            thread.join(5)
