"""An embedded Zenoh router: a Python session in router mode, for machines without ``zenohd``.

``etdeepc up`` embeds one; this process is the same thing standalone (e.g. the router the
solver on another host connects to). Multicast scouting stays off unless asked for.
"""

from __future__ import annotations

import logging
import threading

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, declare_ready
from shared.bus import Bus

log = logging.getLogger(__name__)


class RouterSettings(SingleWorkerSettings):
    """Settings of the router (env prefix ETDEEPC_ROUTER_); ``connect`` meshes it with other routers."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_ROUTER_", cli_prog_name="python -m services.router")

    mode: str = Field("router", pattern="^router$", description="always router")
    connect: list[str] = Field([], description="other routers to mesh with")
    listen: list[str] = Field(["tcp/0.0.0.0:7447"], description="endpoints to listen on")


def run(settings: RouterSettings, stop: threading.Event) -> int:
    """Route until ``stop``."""
    with Bus(settings.bus_config(), "router") as bus:
        declare_ready(bus, settings)
        log.info("router listening on %s", ", ".join(settings.listen))
        while not stop.wait(POLL_S):
            pass
    return 0
