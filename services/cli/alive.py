"""`etdeepc alive SERVICE...`: exit 0 when every named service has its liveliness token (healthchecks)."""

from __future__ import annotations

import argparse
import sys

from services.cli.options import positive_float
from services.cli.remote import add_bus_options, open_session
from shared.topics import SERVICES


def cmd_alive(args: argparse.Namespace) -> int:
    """Wait up to --timeout-s for the tokens; exit 1 naming the missing ones (2 when no router answers)."""
    with open_session(args, args.timeout_s) as bus:
        try:
            bus.wait_alive(args.services, args.timeout_s)
        except TimeoutError as exc:
            print(f"etdeepc: error: alive: {exc}", file=sys.stderr)
            return 1  # not 3 as other timeouts: healthchecks and scripts read 1 as "not (yet) alive"
    print(f"alive: {', '.join(args.services)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the subcommand."""
    p = sub.add_parser("alive", help="check that services are up (their liveliness tokens)",
                       description=cmd_alive.__doc__)
    p.add_argument("services", nargs="+", choices=SERVICES, metavar="SERVICE", help=f"one of {', '.join(SERVICES)}")
    add_bus_options(p)
    p.add_argument("--timeout-s", type=positive_float, default=2.0, help="how long to wait for answers, s (default 2)")
    p.set_defaults(func=cmd_alive)
