"""The solver service: exact plans, typed error replies, several replicas on one key."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.solver.service import SolverSettings
from services.solver.service import run as run_solver
from shared.codec import RemoteError
from shared.messages import SolveReply, SolveRequest
from shared.references import circle, preview
from shared.topics import ERRORS, SOLVE
from shared.wire import solve_request
from tests.integration.conftest import settings_for


def instance(params, t: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)), preview(circle(params), t, 25)


@pytest.fixture
def solver(services, bus, bus_config, dataset_file):
    services(run_solver, settings_for(SolverSettings, bus_config, dataset=dataset_file, replica="solver-a"))
    bus.wait_alive(["solver"], 30)
    client = bus.client(SOLVE, 5)
    assert client.wait_for_server(5)
    return client


def test_reply_is_the_in_process_plan(solver, controller, params):
    u_ini, y_ini, ref = instance(params)
    reply = solver.call(solve_request(u_ini, y_ini, ref, request_id=42))
    plan = controller.solver.solve(u_ini, y_ini, ref)
    assert np.array_equal(reply.u_steps, plan.u_steps) and np.array_equal(reply.y_mm, plan.y_mm)
    assert (reply.request_id, reply.backend, reply.solver_id) == (42, "fast", "solver-a")
    assert 0 < reply.solve_time_s < 0.5


def test_wrong_shapes_get_an_input_error_naming_the_field_and_the_solver_keeps_serving(solver, bus, params):
    u_ini, y_ini, ref = instance(params)
    reports = bus.fifo(ERRORS["solver"])
    with pytest.raises(RemoteError) as info:
        solver.call(solve_request(u_ini[:5], y_ini, ref, request_id=1))
    assert info.value.reply.kind == "input" and info.value.reply.field == "u_ini_steps"
    with pytest.raises(RemoteError) as info:
        solver.call(solve_request(u_ini, y_ini, ref[:3], request_id=1))
    assert info.value.reply.field == "ref_mm"
    for _ in range(5):  # logged and published as well as answered (once the solver knows the subscriber)
        with pytest.raises(RemoteError):
            solver.call(solve_request(u_ini[:5], y_ini, ref, request_id=2))
        if (report := reports.recv_where(lambda r: "u_ini_steps" in r.message, 1.0)) is not None:
            break
    assert report is not None and (report.kind, report.key) == ("input", bus.key(SOLVE))
    with pytest.raises(RemoteError) as info:
        solver.call(SolveRequest(u_ini_steps=[], y_ini_mm=[], ref_mm=[]))
    assert info.value.reply.kind == "input"
    assert solver.call(solve_request(u_ini, y_ini, ref, request_id=2)).request_id == 2


def test_an_oversized_request_is_refused_and_the_solver_keeps_serving(solver, bus, params):
    u_ini, y_ini, ref = instance(params)
    patient = bus.client(SOLVE, 30)  # 2 MB through the router can take seconds on a loaded machine
    with pytest.raises(RemoteError) as info:  # ~2 MB of JSON: refused before it is parsed
        patient.call(solve_request(u_ini, y_ini, np.tile(ref[:1], (60_000, 1)), request_id=1))
    assert info.value.reply.kind == "invalid_request" and "exceeds" in info.value.reply.message
    assert solver.call(solve_request(u_ini, y_ini, ref, request_id=2)).request_id == 2


def test_requests_that_waited_past_their_deadline_are_dropped_unsolved(services, bus, bus_config, dataset_file,
                                                                      params, monkeypatch):
    """A replica busy with a slow solve drops the requests whose callers stopped waiting meanwhile."""
    import shared.remote_solve

    solved, answer, release = [], shared.remote_solve.answer, threading.Event()

    def slow_answer(solver, request, solver_id):
        solved.append(request.request_id)
        if request.request_id == 1:  # held until the hasty callers have given up
            release.wait(10)
        return answer(solver, request, solver_id)

    monkeypatch.setattr(shared.remote_solve, "answer", slow_answer)
    services(run_solver, settings_for(SolverSettings, bus_config, dataset=dataset_file, replica="slow"))
    bus.wait_alive(["solver"], 30)
    hasty, patient = bus.client(SOLVE, 0.2), bus.client(SOLVE, 10)
    assert hasty.wait_for_server(5) and patient.wait_for_server(5)
    u_ini, y_ini, ref = instance(params)

    outcomes = {}

    def ask(client, request_id: int, deadline_s: float) -> None:
        try:
            outcomes[request_id] = client.call(solve_request(u_ini, y_ini, ref, request_id, deadline_s=deadline_s))
        except (TimeoutError, RemoteError) as exc:
            outcomes[request_id] = exc

    first = threading.Thread(target=ask, args=(patient, 1, 10.0))  # a deadline no wait here can pass
    first.start()
    deadline = time.monotonic() + 10
    while not solved:  # request 1 is being solved; 2 and 3 queue behind it
        assert time.monotonic() < deadline, "the solver never took request 1"
        time.sleep(0.01)
    later = [threading.Thread(target=ask, args=(hasty, k, 0.2)) for k in (2, 3)]
    for thread in later:
        thread.start()
    for thread in later:
        thread.join(10)
    time.sleep(0.3)  # 2 and 3 have now waited well past their 0.2 s in the replica's queue
    release.set()
    first.join(10)
    assert isinstance(outcomes[1], SolveReply) and outcomes[1].request_id == 1
    assert isinstance(outcomes[2], TimeoutError) and isinstance(outcomes[3], TimeoutError)
    assert patient.call(solve_request(u_ini, y_ini, ref, 4, deadline_s=10)).request_id == 4
    assert solved == [1, 4]


def test_values_too_large_to_solve_get_a_solver_error_not_an_internal_one(solver, params):
    u_ini, y_ini, ref = instance(params)
    for request in (solve_request(u_ini, np.full_like(y_ini, 1e308), ref, request_id=1),
                    solve_request(np.full_like(u_ini, 1e308), y_ini, ref, request_id=1),
                    solve_request(u_ini, y_ini, np.full_like(ref, 1e308), request_id=1)):
        with pytest.raises(RemoteError) as info:  # finite, but the QP overflows into a NaN plan
            solver.call(request)
        assert info.value.reply.kind == "solver" and "non-finite plan" in info.value.reply.message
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


def stub_replica(bus, name: str, delay_s: float, stop: threading.Event, ref: np.ndarray) -> threading.Thread:
    """A replica in a thread of the test that answers every request with ``ref`` after ``delay_s``."""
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


FROZEN_REPLICA = """
import sys, time
from shared.bus import Bus
from shared.bus_config import BusConfig
from shared.topics import ERRORS, SOLVE
with Bus(BusConfig(mode="client", connect=[sys.argv[1]], multicast_scouting=False), "solver") as bus:
    server = bus.serve(SOLVE)
    bus.declare_alive()
    print("ready", flush=True)
    time.sleep(600)
"""


def test_a_frozen_replica_does_not_stall_the_others(bus, bus_config, params):
    """A replica whose process is stopped (SIGSTOP) takes no queries off the live one, however many
    pile up for it (the querier lets the router drop what the frozen link cannot take)."""
    u_ini, y_ini, ref = instance(params)
    stop = threading.Event()
    frozen = subprocess.Popen([sys.executable, "-c", FROZEN_REPLICA, bus_config.connect[0]], stdout=subprocess.PIPE,
                              text=True, cwd=Path(__file__).resolve().parents[2])
    try:
        assert frozen.stdout.readline().strip() == "ready"
        live = stub_replica(bus, "live", 0.0, stop, ref)
        client = bus.client(SOLVE, 2.0)
        assert client.wait_for_server(5)
        request = solve_request(u_ini, y_ini, ref, request_id=0)
        os.kill(frozen.pid, signal.SIGSTOP)
        for k in range(6000):  # ~25 MB of queries: far more than the frozen link's buffers hold
            try:
                client.call(request)
            except TimeoutError:
                pytest.fail(f"query {k} of 6000 went unanswered: the frozen replica held it up")
    finally:
        stop.set()
        os.kill(frozen.pid, signal.SIGCONT)
        frozen.kill()
        frozen.wait(10)
    live.join(5)


def test_the_first_replica_to_answer_wins(bus, params):
    """A slow replica on the key does not hold back the fast one's reply."""
    u_ini, y_ini, ref = instance(params)
    stop = threading.Event()
    threads = [stub_replica(bus, "slow", 2.0, stop, ref), stub_replica(bus, "fast", 0.0, stop, ref)]
    client = bus.client(SOLVE, 3)
    assert client.wait_for_server(5)
    try:
        for k in range(2):
            start = time.monotonic()
            reply = client.call(solve_request(u_ini, y_ini, ref, request_id=k))
            assert reply.solver_id == "fast" and time.monotonic() - start < 1.5
    finally:
        stop.set()
        for thread in threads:
            thread.join(5)


def test_a_data_seed_beside_a_data_set_file_is_named_as_ignored(services, bus, bus_config, dataset_file, caplog):
    services(run_solver, settings_for(SolverSettings, bus_config, dataset=dataset_file, data_seed=3))
    bus.wait_alive(["solver"], 30)
    assert [r for r in caplog.records if r.levelname == "WARNING" and "data_seed 3 ignored" in r.getMessage()]
