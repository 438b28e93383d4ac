"""The transport floor of `etdeepc bench loop`: a periodic step's messages over the same links, with no work.

Two relay processes stand in for the agent and the solver, with their bus settings (sessions of
the bench's router in the loop's mode, one Zenoh worker each) and their threads (a Zenoh callback hands
each sample or query over a :class:`FifoChannel` to the process's main thread). A timed step sends
what a periodic loop step sends, each payload a real message encoded once beforehand: the bench
publishes a tip pose; the agent relay takes it, queries the solver relay with a solve request,
takes the reply, publishes the command and then the decision message; the bench takes the command.
Nothing is decoded, validated, built or solved. Between a command and the next pose the bench
computes for as long as the loop's stand-in took to step its twin, so the other processes idle
for as long as in the loop (how long a process has idled decides how fast it wakes).

What the loop takes beyond this floor is the loop's own work (decoding, the event-triggered loop,
the solve, building and encoding messages) and the threads it wakes colder; the floor itself is
what Zenoh, the thread hand-overs and the host take at that moment. The relays use their own arm
id, so their tokens and keys never meet the services'.

This is the one module outside the bus adapter that declares Zenoh publishers, subscribers and
queries itself: the adapter's typed ones decode and validate, which is the work the floor leaves
out. It opens its sessions through the adapter and declares with the adapter's options (express,
no consolidation, the adapter's encodings).

Run as ``python -m services.cli.bench_floor agent|solver <endpoint> client|peer`` (by :func:`measure_floor`).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from services.shell import SingleWorkerSettings
from shared.bus import Bus
from shared.bus_config import BusConfig
from shared.bus_query import wait_matched, zenoh_encoding
from shared.channels import FifoChannel
from shared.codec import encode
from shared.deepc.config import DeePCConfig
from shared.errors import EtdeepcError
from shared.messages import ArmCommand, SolveReply, SolveRequest, TipPose, TriggerDecision
from shared.topics import COMMAND, DECISION, SOLVE, TIP

if TYPE_CHECKING:
    from services.cli.processes import ProcessGroup

FLOOR_ARM = "bench-floor"
RELAY_IO_THREADS = SingleWorkerSettings.model_fields["io_threads"].default  # the agent's and the solver's
ROLES = ("agent", "solver")
WAIT_S = 5.0  # a relay step not answered within this long fails the measurement


def _rows(rng: np.random.Generator, n: int, scale: float) -> list[tuple[float, float, float]]:
    return [tuple(row) for row in (rng.standard_normal((n, 3)) * scale).tolist()]


def payloads(seed: int = 0) -> dict[str, bytes]:
    """One periodic step's messages for the solver's windows (T_ini, N), encoded; full-precision
    floats, so their sizes are those of the loop's."""
    rng = np.random.default_rng(seed)
    t_ini, horizon = DeePCConfig().t_ini, DeePCConfig().horizon
    tip = _rows(rng, 1, 100.0)[0]
    return {
        "tip": encode(TipPose(episode=1, step=7, x_mm=tip[0], y_mm=tip[1], z_mm=tip[2])),
        "request": encode(SolveRequest(request_id=8, u_ini_steps=_rows(rng, t_ini, 300.0),
                                       y_ini_mm=_rows(rng, t_ini, 100.0), ref_mm=_rows(rng, horizon, 100.0),
                                       deadline_s=2.0)),
        "reply": encode(SolveReply(request_id=8, u_steps=_rows(rng, horizon, 300.0), y_mm=_rows(rng, horizon, 100.0),
                                   active_bounds=0, backend="fast", iterations=0, solve_time_s=2.5e-5,
                                   solver_id="floor")),
        "command": encode(ArmCommand(episode=1, step=8, motor_steps=_rows(rng, 1, 300.0)[0])),
        "decision": encode(TriggerDecision(
            episode=1, step=8, policy="periodic", proposed=True, solve=True, reason="policy", solve_time_s=1e-3,
            buffer_left=24, motor_steps=_rows(rng, 1, 300.0)[0], ref_mm=_rows(rng, 1, 100.0)[0], backend="fast")),
    }


def _bus(endpoint: str, service: str, mode: str, io_threads: int = RELAY_IO_THREADS) -> Bus:
    """A session as the loop's processes open theirs: a client of the router, or a peer it introduces."""
    listen = ["tcp/127.0.0.1:0"] if mode == "peer" else []
    return Bus(BusConfig(mode=mode, connect=[endpoint], listen=listen, arm_id=FLOOR_ARM, io_threads=io_threads),
               service)


def _serve(items: FifoChannel, handle: Callable[[object], None]) -> None:
    """Hand each item to ``handle`` in this (the main) thread until the parent process is gone."""
    parent = os.getppid()
    while os.getppid() == parent:
        if (item := items.get(0.2)) is not None:
            handle(item)


def relay(role: str, endpoint: str, mode: str) -> None:
    """Run the agent or solver relay until the process that started it has gone (or SIGTERM)."""
    sent = payloads()
    with _bus(endpoint, role, mode) as bus:
        session, items = bus.session, FifoChannel()
        if role == "solver":
            key = SOLVE.key(FLOOR_ARM)
            _queryable = session.declare_queryable(key, items.put)

            def answer(query: zenoh.Query) -> None:
                with query:
                    query.reply(key, sent["reply"], encoding=zenoh_encoding(SolveReply))

            bus.declare_alive()
            _serve(items, answer)
            return
        _poses = session.declare_subscriber(TIP.key(FLOOR_ARM), lambda sample: items.put(sample.payload.to_bytes()))
        querier = session.declare_querier(SOLVE.key(FLOOR_ARM), timeout=WAIT_S, express=True,
                                          consolidation=zenoh.ConsolidationMode.NONE)
        command = session.declare_publisher(COMMAND.key(FLOOR_ARM), encoding=zenoh_encoding(ArmCommand), express=True)
        decision = session.declare_publisher(DECISION.key(FLOOR_ARM), encoding=zenoh_encoding(TriggerDecision),
                                             express=True)
        if not wait_matched(querier, 30):
            raise EtdeepcError("floor relay: no solver relay within 30 s")

        def step(_pose: object) -> None:
            replies = querier.get(payload=sent["request"], encoding=zenoh_encoding(SolveRequest))
            replies.recv()
            command.put(sent["command"])
            decision.put(sent["decision"])

        bus.declare_alive()
        _serve(items, step)


def measure_floor(endpoint: str, steps: int, group: ProcessGroup, mode: str = "client",
                  pause_s: float = 0.0) -> np.ndarray:
    """(steps,) s: the floor's step latencies through the router at ``endpoint``, every session
    in ``mode`` (``"client"`` or ``"peer"``, as :func:`services.cli.bench_loop.run_once`'s).

    The relays run as children of ``group`` (its owner stops them). Between a command and the
    next pose this process computes for ``pause_s`` (it spins), as the loop's stand-in does while
    it steps the twin: the other processes idle meanwhile, as in the loop.
    """
    from services.cli.up import wait_ready  # the bench's side only: the relays need none of the command line

    sent = payloads()
    with _bus(endpoint, "plant", mode, io_threads=0) as bus:  # as the loop's stand-in: Zenoh's pools
        commands: FifoChannel[bytes] = FifoChannel()
        _commands = bus.session.declare_subscriber(COMMAND.key(FLOOR_ARM),
                                                   lambda sample: commands.put(sample.payload.to_bytes()))
        _decisions = bus.session.declare_subscriber(DECISION.key(FLOOR_ARM), lambda sample: None)
        poses = bus.session.declare_publisher(TIP.key(FLOOR_ARM), encoding=zenoh_encoding(TipPose), express=True)
        for role in ("solver", "agent"):  # the agent relay waits for the solver relay's queryable
            group.start(f"floor-{role}", "services.cli.bench_floor", [role, endpoint, mode])
            wait_ready(bus, group, [role], 60)
        if not wait_matched(poses, 10):
            raise EtdeepcError("bench floor: the agent relay's subscription never reached the bench")
        latency_s = np.empty(steps)
        for i in range(steps):
            begin = time.perf_counter()
            poses.put(sent["tip"])
            if commands.get(WAIT_S) is None:
                group.check()
                raise EtdeepcError(f"bench floor: no command for step {i} within {WAIT_S:g} s")
            arrived = time.perf_counter()
            latency_s[i] = arrived - begin
            while time.perf_counter() - arrived < pause_s:
                pass
        return latency_s


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ROLES or sys.argv[3] not in ("client", "peer"):
        sys.exit(f"usage: python -m services.cli.bench_floor {'|'.join(ROLES)} <endpoint> client|peer")
    relay(*sys.argv[1:])
