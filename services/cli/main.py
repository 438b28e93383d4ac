"""The ``etdeepc`` command line."""

from __future__ import annotations

import argparse
import logging
import sys

from pydantic import ValidationError

from services.cli import alive, bench, collect, evaluate, figures, mcap_cmd, sweep, train, up
from shared.errors import EtdeepcError


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="etdeepc", description="RL-based event-triggered SVD-DeePC for a cable-driven soft arm.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (collect, evaluate, bench, train, sweep, figures, up, mcap_cmd, alive):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 for bad input or a failed solve)."""
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return args.func(args)
    except (EtdeepcError, ValidationError) as exc:
        print(f"etdeepc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("etdeepc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
