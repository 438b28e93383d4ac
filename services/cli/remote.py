"""What the commands that talk to a running deployment share (`alive`, `run`, `train-job`): the bus
options, the session, waiting for a service, and a query that Ctrl-C can interrupt.

Exit statuses of `run` and `train-job`: 0 done; 2 the request was refused or failed (bad input,
``busy``, a failed episode or job, no router); 3 nothing answered in time (the service is not
alive, no reply, a job that went silent), as a service exits 3 when its peers do not turn up.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

from shared.bus import Bus, BusError, Client
from shared.bus_config import DEFAULT_ENDPOINT, BusConfig
from shared.codec import RemoteError
from shared.errors import EtdeepcError
from shared.messages import Message
from shared.topics import CLI, DEFAULT_ARM, SERVICES, alive_key

Q = TypeVar("Q", bound=Message)
R = TypeVar("R", bound=Message)
TIMED_OUT = 3  # exit status when nothing answered in time
_POLL_S = 0.2  # how often a waiting command lets Ctrl-C in, s


def add_bus_options(parser: argparse.ArgumentParser) -> None:
    """--connect, --mode, --zenoh-config and --arm-id."""
    group = parser.add_argument_group("bus")
    group.add_argument("--connect", action="append", default=[],
                       help=f"router endpoint, repeatable (default {DEFAULT_ENDPOINT}, or the --zenoh-config file's)")
    group.add_argument("--mode", choices=("client", "peer"), default=None,
                       help="Zenoh session mode (default client, or the --zenoh-config file's)")
    group.add_argument("--zenoh-config", type=Path, default=None,
                       help="Zenoh JSON5 file (e.g. deploy/zenoh/client.json5); the options above override it")
    group.add_argument("--arm-id", default=DEFAULT_ARM, help=f"arm of the keys (default {DEFAULT_ARM})")


def open_session(args: argparse.Namespace, connect_timeout_s: float) -> Bus:
    """A session with the options of :func:`add_bus_options`; giving up connecting after
    ``connect_timeout_s`` s is an :class:`EtdeepcError` naming the command."""
    fields: dict[str, object] = {"arm_id": args.arm_id, "connect_timeout_s": connect_timeout_s}
    if args.zenoh_config is not None:
        fields["zenoh_config"] = args.zenoh_config
    if args.connect or args.zenoh_config is None:
        fields["connect"] = args.connect or [DEFAULT_ENDPOINT]
    if getattr(args, "mode", None) is not None:
        fields["mode"] = args.mode
    try:
        return Bus(BusConfig(**fields), CLI)
    except BusError as exc:
        raise EtdeepcError(f"{args.command}: {exc.reason}") from None


def wait_for_service(bus: Bus, client: Client, service: str, timeout_s: float, peers: Iterable[str] = ()) -> None:
    """Until ``service`` and its ``peers`` have their liveliness tokens and this session knows the
    service's queryable; raises TimeoutError naming what did not come within ``timeout_s`` s."""
    try:
        bus.wait_alive([service], timeout_s)
    except TimeoutError:
        raise TimeoutError(f"the {service} is not alive after {timeout_s:g} s (no token on "
                           f"{alive_key(service, bus.arm_id)}): is it running and connected to the router?") from None
    if not client.wait_for_server(timeout_s):  # the token can come before the queryable is known
        raise TimeoutError(f"the {service} is alive but {client.key} was not seen within {timeout_s:g} s")
    try:
        bus.wait_alive(peers, timeout_s)
    except TimeoutError as exc:
        raise TimeoutError(f"the {service} is alive, but these services it needs are {exc}") from None


def call(client: Client[Q, R], request: Q, each_poll: Callable[[], None] | None = None) -> R:
    """``client.call(request)`` in a helper thread, so that Ctrl-C stops the wait (a Zenoh query
    blocks the thread that waits for its reply until its deadline); ``each_poll`` runs in the
    caller's thread meanwhile, every 0.2 s, and may raise to stop waiting."""
    result: dict[str, object] = {}

    def ask() -> None:
        try:
            result["reply"] = client.call(request)
        except BaseException as exc:  # handed to the caller's thread
            result["error"] = exc

    worker = threading.Thread(target=ask, daemon=True, name=f"query {client.key}")
    worker.start()
    while worker.is_alive():
        worker.join(_POLL_S)
        if each_poll is not None:
            each_poll()
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    return result["reply"]  # type: ignore[return-value]


def service_list(text: str) -> list[str]:
    """argparse type of ``--require``: comma-separated service names ("" for none)."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in SERVICES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown service {unknown[0]!r}; one of {', '.join(SERVICES)}")
    return names


def refusal(service: str, error: RemoteError) -> str:
    """A typed error reply in words, naming the field the service blamed."""
    reply = error.reply
    message = reply.message
    if reply.field and reply.field not in message:
        message = f"{reply.field}: {message}"
    article = "an" if reply.kind[0] in "aeiou" else "a"
    return f"the {service} answered with {article} {reply.kind} error: {message}"


def timed_out(command: str, error: TimeoutError) -> int:
    """Say that nothing answered in time (one line on stderr); returns the exit status."""
    print(f"etdeepc: error: {command}: {error}", file=sys.stderr)
    return TIMED_OUT
