"""`etdeepc alive SERVICE...`: exit 0 when every named service has its liveliness token (healthchecks)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.cli.options import positive_float
from shared.bus import Bus, BusError
from shared.bus_config import DEFAULT_ENDPOINT, BusConfig
from shared.errors import EtdeepcError
from shared.topics import DEFAULT_ARM, SERVICES


def cmd_alive(args: argparse.Namespace) -> int:
    """Wait up to --timeout-s for the tokens; exit 1 naming the missing ones (2 when no router answers)."""
    fields: dict[str, object] = {"arm_id": args.arm_id, "connect_timeout_s": args.timeout_s}
    if args.zenoh_config is not None:
        fields["zenoh_config"] = args.zenoh_config
    if args.connect or args.zenoh_config is None:
        fields["connect"] = args.connect or [DEFAULT_ENDPOINT]
    try:
        bus = Bus(BusConfig(**fields), "router")  # a session needs a service name; alive declares no token
    except BusError as exc:
        raise EtdeepcError(f"alive: {exc.reason}") from None
    with bus:
        try:
            bus.wait_alive(args.services, args.timeout_s)
        except TimeoutError as exc:
            print(exc, file=sys.stderr)
            return 1
    print(f"alive: {', '.join(args.services)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the subcommand."""
    p = sub.add_parser("alive", help="check that services are up (their liveliness tokens)",
                       description=cmd_alive.__doc__)
    p.add_argument("services", nargs="+", choices=SERVICES, metavar="SERVICE", help=f"one of {', '.join(SERVICES)}")
    p.add_argument("--connect", action="append", default=[], help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", type=Path, default=None, help="Zenoh JSON5 file (e.g. deploy/zenoh/client.json5)")
    p.add_argument("--arm-id", default=DEFAULT_ARM, help=f"arm of the keys (default {DEFAULT_ARM})")
    p.add_argument("--timeout-s", type=positive_float, default=2.0, help="how long to wait for answers, s (default 2)")
    p.set_defaults(func=cmd_alive)
