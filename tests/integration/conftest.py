"""Fixtures of the integration tests: a real Zenoh router per test (free TCP port on loopback,
multicast scouting off), client sessions on it, and services run in threads with their own stop flag.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from shared.bus import Bus
from shared.bus_config import BusConfig
from shared.bus_router import free_endpoint, open_local_router
from shared.dataset import Dataset


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    return int(free_endpoint().rsplit(":", 1)[1])


@pytest.fixture
def endpoint() -> Iterator[str]:
    """A fresh embedded router; yields its endpoint."""
    router, endpoint = open_local_router()
    yield endpoint
    router.close()


@pytest.fixture
def bus_config(endpoint: str) -> BusConfig:
    """Client settings for the test's router."""
    return BusConfig(mode="client", connect=[endpoint], multicast_scouting=False)


@pytest.fixture
def bus(bus_config: BusConfig) -> Iterator[Bus]:
    """The test's own session (it speaks as the agent unless a test opens another)."""
    with Bus(bus_config, "agent") as session:
        yield session


@dataclass
class RunningService:
    """A service ``run`` in a thread; ``stop()`` asks it to finish and waits."""

    name: str
    thread: threading.Thread
    stop_flag: threading.Event
    result: dict = field(default_factory=dict)

    def stop(self, timeout_s: float = 15.0) -> int | None:
        self.stop_flag.set()
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), f"{self.name} did not stop within {timeout_s} s"
        if "error" in self.result:
            raise self.result["error"]
        return self.result.get("rc")


@pytest.fixture
def services() -> Iterator[Callable[..., RunningService]]:
    """Start services in threads: ``start(run, settings)``; all are stopped (and checked) at teardown.

    They run with ``freeze_heap`` off unless a test sets it: the heap is the test process's.
    """
    running: list[RunningService] = []

    def start(run: Callable, settings: object, name: str | None = None) -> RunningService:
        if getattr(settings, "freeze_heap", False) and "freeze_heap" not in settings.model_fields_set:
            settings = settings.model_copy(update={"freeze_heap": False})  # the test process's heap is not theirs
        stop = threading.Event()
        service = RunningService(name or run.__module__, None, stop)  # type: ignore[arg-type]

        def target() -> None:
            try:
                service.result["rc"] = run(settings, stop)
            except BaseException as exc:  # surfaced at stop()
                service.result["error"] = exc

        service.thread = threading.Thread(target=target, daemon=True, name=service.name)
        service.thread.start()
        running.append(service)
        return service

    yield start
    for service in reversed(running):
        service.stop_flag.set()
    for service in reversed(running):
        if service.thread.is_alive() or service.result:
            service.stop()


@pytest.fixture(scope="session")
def dataset_file(dataset: Dataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's data set saved as a file, as the solver service loads it."""
    return dataset.save(tmp_path_factory.mktemp("data") / "dataset.npz")


def settings_for(cls: type, config: BusConfig, **fields: object):
    """A service's settings on the test's bus (no command line, environment ignored where given)."""
    return cls(**config.model_dump(), **fields)


def start_loop_services(start: Callable[..., RunningService], config: BusConfig, dataset: Path,
                        **agent_fields: object) -> list[RunningService]:
    """Plant, mocap, solver and agent (lockstep) on ``config``'s router."""
    from services.agent.service import AgentSettings
    from services.agent.service import run as run_agent
    from services.mocap.service import MocapSettings
    from services.mocap.service import run as run_mocap
    from services.plant.service import PlantSettings
    from services.plant.service import run as run_plant
    from services.solver.service import SolverSettings
    from services.solver.service import run as run_solver

    return [start(run_plant, settings_for(PlantSettings, config), "plant"),
            start(run_mocap, settings_for(MocapSettings, config), "mocap"),
            start(run_solver, settings_for(SolverSettings, config, dataset=dataset, replica="solver-a"), "solver"),
            start(run_agent, settings_for(AgentSettings, config, **agent_fields), "agent")]
