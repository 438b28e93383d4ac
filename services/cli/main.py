"""The ``etdeepc`` command line."""

from __future__ import annotations

import argparse
import importlib.metadata
import logging
import signal
import sys
import tomllib
from pathlib import Path

from pydantic import ValidationError

from services.cli import (
    alive,
    bench,
    check_arm,
    collect,
    evaluate,
    figures,
    mcap_cmd,
    run_episode,
    sweep,
    train,
    train_job,
    up,
)
from services.cli.processes import Terminated, sigterm_interrupts
from shared.errors import EtdeepcError
from shared.validate import first_problem


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line naming the command (``--help`` shows the usage)."""

    def error(self, message: str):  # argparse's signature
        self.exit(2, f"{self.prog}: error: {message}\n")


def package_version() -> str:
    """The installed package's version; from a source tree that is not installed, its pyproject.toml's."""
    try:
        return importlib.metadata.version("etdeepc")
    except importlib.metadata.PackageNotFoundError:
        pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
        try:
            return tomllib.loads(pyproject.read_text())["project"]["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "unknown"


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand."""
    parser = _Parser(
        prog="etdeepc", description="RL-based event-triggered SVD-DeePC for a cable-driven soft arm.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (collect, evaluate, bench, train, sweep, figures, up, mcap_cmd, alive, run_episode, train_job,
                   check_arm):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 for bad input or a failed solve)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        with sigterm_interrupts():  # SIGTERM unwinds as Ctrl-C does: a training run keeps what it reached
            return args.func(args)
    except EtdeepcError as exc:
        print(f"etdeepc: error: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:  # a setting out of range: its first problem, on one line
        print(f"etdeepc: error: {first_problem(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"etdeepc: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM where a command turns it into one
        terminated = isinstance(exc, Terminated)
        print(f"etdeepc: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        if argv is None:  # the process ends now: a second Ctrl-C must not break its exit handlers
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        return 128 + (signal.SIGTERM if terminated else signal.SIGINT)


if __name__ == "__main__":
    sys.exit(main())
