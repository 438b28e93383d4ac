"""An embedded Zenoh router: a Python session in router mode (no zenohd needed), on given endpoints
or on a free loopback port (``etdeepc up``, the benchmarks, the tests)."""

from __future__ import annotations

import logging
import socket

from shared.bus import Bus
from shared.bus_config import router_config
from shared.bus_session import BusError
from shared.topics import DEFAULT_ARM

log = logging.getLogger(__name__)


def open_router(listen: list[str], arm_id: str = DEFAULT_ARM, io_threads: int = 0) -> Bus:
    """An embedded Zenoh router listening on ``listen``; its token is ``alive/router``.

    ``io_threads`` as in :class:`BusConfig`: keep 0 (Zenoh's pools) where the process also runs
    Python work that can hold the GIL, since a single worker would stall routing meanwhile.
    """
    bus = Bus(router_config(listen, arm_id, io_threads), "router")
    bus.declare_alive()
    return bus


def free_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` for a port nothing listens on right now (another process may take
    it before it is used: :func:`open_local_router` tries again then)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def open_local_router(arm_id: str = DEFAULT_ARM, io_threads: int = 0, attempts: int = 5) -> tuple[Bus, str]:
    """An embedded router on a free loopback port, and its endpoint.

    A port found free can be taken before the router binds it (by any process's outgoing
    connection, say); the router then tries another one, up to ``attempts`` ports in all, and
    raises the last :class:`BusError` when none was free.
    """
    for _ in range(attempts - 1):
        endpoint = free_endpoint()
        try:
            return open_router([endpoint], arm_id, io_threads), endpoint
        except BusError as exc:
            log.info("%s; trying another port", exc)
    endpoint = free_endpoint()
    return open_router([endpoint], arm_id, io_threads), endpoint
