"""An embedded Zenoh router: a Python session in router mode, for machines without ``zenohd``.

``etdeepc up`` embeds one; this process is the same thing standalone (e.g. the router the
solver on another host connects to). Multicast scouting stays off unless asked for.
"""

from __future__ import annotations

import logging
import threading

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, ServiceSettings, declare_ready
from shared.bus import Bus
from shared.bus_config import IO_THREADS_HELP, MAX_IO_THREADS

log = logging.getLogger(__name__)


class RouterSettings(ServiceSettings):
    """Settings of the router (env prefix ETDEEPC_ROUTER_); ``connect`` meshes it with other routers.

    Zenoh's own thread pools by default: on a single worker, the links a router accepts run their
    receive and send work on that worker, which then blocks on a full send queue only it can drain
    (a publisher faster than a subscriber for a few seconds), and Zenoh closes the link after 5 s.
    """

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_ROUTER_", cli_prog_name="python -m services.router")

    mode: str = Field("router", pattern="^router$", description="always router")
    connect: list[str] = Field([], description="other routers to mesh with")
    listen: list[str] = Field(["tcp/127.0.0.1:7447"], description="endpoints to listen on (loopback: this host only; "
                              "tcp/0.0.0.0:7447 opens the router, which has no access control, to every network)")
    io_threads: int = Field(0, ge=0, le=MAX_IO_THREADS,
                            description=IO_THREADS_HELP + " (1 saves about 0.1 ms a loop step, but a subscriber "
                            "slower than its publishers for 5 s then loses messages)")


def run(settings: RouterSettings, stop: threading.Event) -> int:
    """Route until ``stop``."""
    with Bus(settings.bus_config(), "router") as bus:
        declare_ready(bus, settings)
        log.info("router listening on %s", ", ".join(settings.listen))
        while not stop.wait(POLL_S):
            pass
    return 0
