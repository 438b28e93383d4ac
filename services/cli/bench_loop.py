"""`etdeepc bench loop`: pose -> decision -> (solve) -> command round trip over the router.

An embedded router on loopback; the solver and the agent run as their own processes; this process
stands in for plant and mocap (it declares their liveliness tokens, answers ``plant/reset`` and
steps the twin on each command). Its embedded router keeps Zenoh's own thread pools, as the
router service and ``etdeepc up`` do (``router_io_threads=1`` measures a single worker), and it
settles its heap before the run. The timed span starts when a
tip pose is published and ends when the command it causes arrives, so it holds the agent's policy,
supervisor, the solver query (two router round trips) and the command; the twin's step is outside
it. The stand-in also takes the agent's decision messages (a recorder would), which tell the steps
that solved from those that did not.

After each episode the same router carries the run's transport floor (:mod:`services.cli.bench_floor`):
a periodic step's messages between relays that do no work, the stand-in computing between steps for as
long as its twin steps took (median). The loop's latency less the floor is what the loop's own work
costs at that moment.
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from services.cli.bench_floor import measure_floor
from services.cli.processes import ProcessGroup
from services.cli.up import wait_ready
from services.shell import serve_in_thread, settle_heap
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.bus import Bus, Request
from shared.bus_config import BusConfig
from shared.bus_router import open_local_router
from shared.errors import EtdeepcError, InputError
from shared.messages import ArmState, EpisodeRequest, EpisodeSummary, ResetRequest, TipPose
from shared.policy_spec import parse_policy
from shared.topics import COMMAND, DECISION, RESET, RUN, TIP
from shared.wire import vec3

log = logging.getLogger(__name__)


class TwinStandIn:
    """Plant and mocap in one: reset on request, one tip pose per command, time stamps kept."""

    def __init__(self, bus: Bus) -> None:
        self.arm = SimArm(ArmParams(), seed=0)
        self.poses = bus.publisher(TIP)
        self.commands = bus.fifo(COMMAND)
        self.decisions = bus.fifo(DECISION)
        self.episode = 0
        self.published_at: dict[int, float] = {}
        self.latency_s: list[float] = []
        self.step_s: list[float] = []  # from a command's arrival to the next pose's publication

    def reset(self, request: Request[ResetRequest, ArmState]) -> None:
        """Answer ``plant/reset`` with the start pose and publish that pose (step -1)."""
        start = self.arm.reset(request.message.seed)
        self.episode = request.message.episode
        request.reply(ArmState(episode=self.episode, step=-1, motor_steps=(0.0, 0.0, 0.0),
                               sim_tip_mm=vec3(start.tip_mm)))
        self._publish(-1, start.tip_mm)

    def _publish(self, step: int, tip: np.ndarray) -> None:
        pose = TipPose(episode=self.episode, step=step, x_mm=float(tip[0]), y_mm=float(tip[1]), z_mm=float(tip[2]))
        self.published_at[step] = time.perf_counter()
        self.poses.put(pose)

    def serve(self, steps: int, stop: threading.Event, check: Callable[[], None]) -> None:
        """Answer ``steps`` commands (the round trip is timed from pose t-1 to command t); ``check``
        runs whenever no command came for 0.2 s (it raises when a child process has died)."""
        for _ in range(steps):
            command = None
            while command is None and not stop.is_set():
                if (command := self.commands.recv(0.2)) is None:
                    check()
            if command is None:
                return
            arrived = time.perf_counter()
            self.latency_s.append(arrived - self.published_at[command.step - 1])
            measured = self.arm.step(np.asarray(command.motor_steps))
            self._publish(command.step, measured.tip_mm)
            self.step_s.append(self.published_at[command.step] - arrived)

    def solved(self, steps: int, timeout_s: float = 10.0) -> np.ndarray:
        """(steps,) bool: delta_t of each step, from the agent's decision messages (sent after each command)."""
        flags: dict[int, bool] = {}
        deadline = time.monotonic() + timeout_s
        while len(flags) < steps and (remaining := deadline - time.monotonic()) > 0:
            decision = self.decisions.recv_where(lambda d: d.episode == self.episode, remaining)
            if decision is not None:
                flags[decision.step] = decision.solve
        if len(flags) < steps:
            raise EtdeepcError(f"bench: decision messages of {steps - len(flags)} of {steps} steps did not arrive")
        return np.array([flags[t] for t in range(steps)])


class Run(NamedTuple):
    """What one run measured."""

    latency_s: np.ndarray  # (steps,) s, pose published -> command arrived
    solved: np.ndarray  # (steps,) bool, delta_t of each step
    summary: EpisodeSummary
    floor_s: np.ndarray  # (steps,) s, the transport floor's steps; (0,) when it could not be measured
    pause_s: float  # the stand-in's median twin step, which the floor spent computing between steps


def run_once(steps: int, policy: str, backend: str, mode: str, router_io_threads: int = 0) -> Run:
    """One episode of ``steps`` through fresh agent and solver processes, then the transport floor over ``steps``.

    ``mode="client"`` routes every message through the router; ``"peer"`` lets the sessions open
    direct links once the router has introduced them.
    """
    router, endpoint = open_local_router(io_threads=router_io_threads)
    with router, tempfile.TemporaryDirectory(prefix="etdeepc-bench-") as tmp, \
            ProcessGroup(Path(tmp), stop_order=["agent", "solver"]) as group:
        links = ["--mode", "peer", "--listen", "tcp/127.0.0.1:0"] if mode == "peer" else ["--mode", "client"]
        bus_args = ["--connect", endpoint, "--log-level", "WARNING", *links]
        group.start("solver", "services.solver", [*bus_args, "--backend", backend, "--replica", "bench"])
        group.start("agent", "services.agent", [*bus_args, "--policy", policy, "--solve-deadline-s", "2"])
        own = BusConfig(connect=[endpoint], mode=mode, listen=["tcp/127.0.0.1:0"] if mode == "peer" else [])
        with Bus(own, "plant") as bus:
            twin = TwinStandIn(bus)
            stop = threading.Event()
            resets = serve_in_thread(bus.serve(RESET), twin.reset, stop)
            settle_heap()
            bus.declare_alive()
            wait_ready(router, group, ["agent", "solver"], 120)
            result: dict[str, object] = {}

            def run() -> None:
                try:
                    client = router.client(RUN, 600)
                    client.wait_for_server(60)
                    result["summary"] = client.call(EpisodeRequest(steps=steps, seed=0))
                except (EtdeepcError, TimeoutError) as exc:
                    result["error"] = exc
                    stop.set()  # the stand-in stops waiting for commands

            episode = threading.Thread(target=run, daemon=True)
            episode.start()
            twin.serve(steps, stop, group.check)
            episode.join(60)
            if episode.is_alive():
                result.setdefault("error", TimeoutError("no episode summary within 60 s of the last command"))
            stop.set()
            resets.join()
            solved = twin.solved(steps) if "error" not in result else None
        group.stop_all()
        if "error" in result:
            logs = "".join(f"\n--- {name} log (end) ---\n{group.log_tail(name)}" for name in ("agent", "solver"))
            raise EtdeepcError(f"bench episode failed: {result['error']}{logs}")
        pause_s = float(np.median(twin.step_s))
        try:
            floor_s = measure_floor(endpoint, steps, group, mode, pause_s)
        except (EtdeepcError, TimeoutError) as exc:  # the episode's numbers stand without it
            log.warning("the transport floor of this run was not measured: %s", exc)
            floor_s = np.empty(0)
    return Run(np.asarray(twin.latency_s), solved, result["summary"], floor_s, pause_s)


def bench_loop(steps: int = 1000, policy: str = "periodic", backend: str = "fast", warmup: int = 20,
               mode: str = "client", repeats: int = 1, router_io_threads: int = 0) -> dict:
    """``repeats`` episodes of ``steps`` (see :func:`run_once`); latency percentiles in ms.

    The first ``warmup`` steps of each run are dropped; ``p50_ms`` and ``p99_ms`` are over the
    timed steps of all runs together, ``solving_steps`` and ``skipping_steps`` split them by
    delta_t, ``transport_floor`` gives the same for the runs' floors, and ``runs`` gives each
    run's own (``floor_p50_ms``: its floor's median; ``floor_pause_ms``: how long the floor computed
    between steps). ``cpus`` is the CPU
    affinity the processes ran with (``taskset`` changes it; the services inherit it).
    """
    if repeats < 1:
        raise InputError("repeats", f"must be at least 1, got {repeats}")
    parse_policy(policy)  # a bad policy is named here, not by an agent that never comes up
    if steps <= warmup:
        raise InputError("steps", f"must exceed the {warmup} warm-up steps, got {steps}")
    timed, kinds, summaries, runs, floors = [], [], [], [], []
    for i in range(repeats):
        run = run_once(steps, policy, backend, mode, router_io_threads)
        ms, floor_ms = run.latency_s[warmup:] * 1e3, run.floor_s[warmup:] * 1e3
        timed.append(ms)
        kinds.append(run.solved[warmup:])
        summaries.append(run.summary)
        floors.append(floor_ms)
        runs.append(_percentiles(ms) | {"floor_p50_ms": _percentiles(floor_ms)["p50_ms"],
                                        "floor_pause_ms": 1e3 * run.pause_s})
        log.info("run %d of %d: p50 %.3f ms, p99 %.3f ms (floor p50 %s ms)", i + 1, repeats, runs[-1]["p50_ms"],
                 runs[-1]["p99_ms"], "--" if runs[-1]["floor_p50_ms"] is None else f"{runs[-1]['floor_p50_ms']:.3f}")
    ms, solved, floor_ms = np.concatenate(timed), np.concatenate(kinds), np.concatenate(floors)
    solves = sum(s.solves for s in summaries)
    return {**_percentiles(ms), "steps": int(len(ms)), "mean_ms": float(ms.mean()), "max_ms": float(ms.max()),
            "solving_steps": _percentiles(ms[solved]) | {"steps": int(solved.sum())},
            "skipping_steps": _percentiles(ms[~solved]) | {"steps": int((~solved).sum())},
            "transport_floor": _percentiles(floor_ms) | {"steps": int(len(floor_ms))},
            "runs": runs, "warmup_steps": warmup,
            "policy": policy, "backend": backend, "trigger_rate": float(np.mean([s.trigger_rate for s in summaries])),
            "cpus": sorted(os.sched_getaffinity(0)),
            "solve_round_trip_mean_ms": 1e3 * sum(s.decision_time_s for s in summaries) / max(solves, 1),
            "solve_failures": sum(s.solve_failures for s in summaries),
            "links": "tcp loopback, " + ("client sessions through one router" if mode == "client"
                                         else "peers introduced by one router"),
            "router_io_threads": router_io_threads}


def _percentiles(ms: np.ndarray) -> dict[str, float | None]:
    """p50 and p99 of latencies in ms (None for no steps)."""
    if len(ms) == 0:
        return {"p50_ms": None, "p99_ms": None}
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}
