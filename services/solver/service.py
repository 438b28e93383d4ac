"""The solver: SVD-DeePC plans on the ``solver/solve`` queryable.

Stateless per request (the reply depends only on the request and the data set), so several
replicas can serve the same key; each reply names its replica, backend and solve time. Bad
requests get a typed error reply (``input`` names the field, ``solver`` for a failed solve). A request
that waited here longer than its ``deadline_s`` is answered ``busy`` without being solved: its caller
has stopped waiting, and solving it would delay the requests queued behind it.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.shell import SingleWorkerSettings, answer_requests, declare_ready
from shared.bus import Request, open_bus
from shared.deepc.config import Rank, checked_rank
from shared.limits import Seed
from shared.messages import Backend, SolveReply, SolveRequest
from shared.topics import SOLVE

log = logging.getLogger(__name__)


class SolverSettings(SingleWorkerSettings):
    """Settings of the solver service (env prefix ETDEEPC_SOLVER_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_SOLVER_", cli_prog_name="python -m services.solver")

    dataset: Path | None = Field(None, description="data set (.npz from `etdeepc collect`); None: collect one now")
    data_seed: Seed = Field(0, description="noise seed when the data set is collected here")
    rank: Rank = Field("full", description="SVD truncation r >= 1, or 'full' for the numerical rank")
    backend: Backend = Field("fast", description="QP backend")
    replica: str = Field(f"{socket.gethostname()}-{os.getpid()}", description="name of this replica in replies")

    _rank = field_validator("rank")(checked_rank)


def run(settings: SolverSettings, stop: threading.Event) -> int:
    """Build the controller once, then answer solve requests until ``stop``."""
    from shared.controller import build_controller, load_dataset
    from shared.deepc.config import DeePCConfig
    from shared.remote_solve import answer

    if settings.dataset is not None and "data_seed" in settings.model_fields_set:
        log.warning("data_seed %d ignored: %s was collected with its own noise seed", settings.data_seed,
                    settings.dataset)
    dataset = load_dataset(settings.dataset, settings.data_seed)
    if stop.is_set():  # stopped while collecting: the model would take seconds more
        return 0
    controller = build_controller(dataset, DeePCConfig(rank=settings.rank), settings.backend)
    solver = controller.solver

    def handle(request: Request[SolveRequest, SolveReply]) -> None:
        deadline_s = request.message.deadline_s
        if deadline_s is not None and (waited_s := request.waited_s()) > deadline_s:
            # its caller has stopped waiting: solving it would only delay the requests behind it
            log.warning("request %d dropped: it waited %.3f s here, past its %g s deadline",
                        request.message.request_id, waited_s, deadline_s)
            request.fail("busy", f"not solved: it waited {waited_s:.3f} s in {settings.replica}'s queue, "
                                 f"past its {deadline_s:g} s deadline")
            return
        request.reply(answer(solver, request.message, settings.replica))

    with open_bus(settings, "solver") as bus:
        server = bus.serve(SOLVE)
        declare_ready(bus, settings)
        log.info("solver %s ready on %s (backend %s, r = %d)", settings.replica, server.key, solver.name,
                 controller.model.r)
        answer_requests(server, handle, stop)
    return 0
