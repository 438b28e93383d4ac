"""What every service process shares: its settings base class, signal handling and the entry point.

A service is ``run(settings, stop) -> exit status``: open the bus, declare everything, declare
its liveliness token, then loop until ``stop`` is set (SIGTERM or SIGINT). Tests run the same
``run`` in a thread with their own ``stop`` event.
"""

from __future__ import annotations

import difflib
import faulthandler
import gc
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Literal, TypeVar

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, CliApp, SettingsConfigDict, SettingsError

from services.cpu_latency import CPU_LATENCY_HELP, cpu_latency_request
from shared.bus import Bus, Request, Server
from shared.bus_config import IO_THREADS_HELP, MAX_IO_THREADS, BusConfig
from shared.bus_session import zenoh_logs
from shared.errors import EtdeepcError, InputError, SolverError
from shared.validate import first_problem

log = logging.getLogger(__name__)

S = TypeVar("S", bound="ProcessSettings")
POLL_S = 0.2  # how often a waiting service loop looks at its stop flag
FREEZE_HEAP_HELP = ("once started (the agent also before each episode), collect garbage and freeze what survives "
                    "(gc.freeze), so that no full collection over the start-up heap (20-80 ms) pauses a control step")


class ProcessSettings(BaseSettings):
    """Logging, and how settings are read; the base of every process's settings."""

    model_config = SettingsConfigDict(cli_kebab_case=True, cli_implicit_flags=True, cli_hide_none_type=True,
                                      cli_avoid_json=True, env_nested_delimiter="__", extra="forbid")

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="logging level")


class ServiceSettings(ProcessSettings, BusConfig):
    """Bus options plus logging; each service extends it with its own fields and env prefix."""

    cpu_latency_us: int | None = Field(None, ge=0, description=CPU_LATENCY_HELP)
    freeze_heap: bool = Field(True, description=FREEZE_HEAP_HELP)


class SingleWorkerSettings(ServiceSettings):
    """Settings of a service alone in its process whose threads never hold the GIL for long
    (plant, mocap, solver, agent): one Zenoh worker by default, the fewest hand-offs."""

    io_threads: int = Field(1, ge=0, le=MAX_IO_THREADS, description=IO_THREADS_HELP)


def parse_settings(cls: type[S], argv: list[str] | None = None) -> S:
    """Settings from the command line (``argv``, default sys.argv[1:]) over the environment.

    Raises:
        SettingsError: an environment variable with the service's prefix names no setting (a typo
            would otherwise leave the default in force without a word).
    """
    check_environment(cls, os.environ)
    return CliApp.run(cls, cli_args=sys.argv[1:] if argv is None else argv)


def check_environment(cls: type[ProcessSettings], environ: Mapping[str, str]) -> None:
    """Refuse a variable ``<env_prefix><NAME>`` (or ``<env_prefix><NAME>__<field>``) whose NAME is
    no field of ``cls``, suggesting the closest one. Names compare case-insensitively, as the
    settings read them; a group's fields are checked by the group's own model."""
    prefix = cls.model_config.get("env_prefix", "").upper()
    if not prefix:
        return
    fields = {name.upper() for name in cls.model_fields}
    for var in sorted(environ):
        if not var.upper().startswith(prefix) or len(var) == len(prefix):
            continue
        name = var[len(prefix):].upper().split("__", 1)[0]
        if name not in fields:
            close = difflib.get_close_matches(name, fields, n=1)
            hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
            raise SettingsError(f"{var}: {cls.__name__} has no setting {name.lower()!r}{hint}")


def settings_problem(cls: type[ProcessSettings], exc: SettingsError) -> str:
    """``exc`` in words: for a value the environment or the command line gave that does not parse
    (a list or a group is JSON), the variable or option and the parser's reason."""
    source = re.fullmatch(r'error parsing value for field "(\w+)" from source "(Env|Cli)SettingsSource"', str(exc))
    if source is None or exc.__cause__ is None:
        return str(exc)
    field = source.group(1)
    given = (cls.model_config.get("env_prefix", "").upper() + field.upper() if source.group(2) == "Env"
             else "--" + field.replace("_", "-"))
    return f"{given}: not a valid value for {field} (lists and groups are JSON): {exc.__cause__}"


def install_stop_signals(stop: threading.Event) -> None:
    """Set ``stop`` on SIGTERM and SIGINT (main thread only)."""
    def handler(signum: int, _frame: object) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def main(cls: type[S], run: Callable[[S, threading.Event], int], argv: list[str] | None = None) -> int:
    """Entry point of ``python -m services.<name>``: parse, configure logging, run until stopped."""
    try:
        settings = parse_settings(cls, argv)
    except ValidationError as exc:
        print(f"invalid settings: {first_problem(exc)}", file=sys.stderr)
        return 2
    except SettingsError as exc:
        print(f"invalid settings: {settings_problem(cls, exc)}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    install_stop_signals(stop)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: every thread's stack to stderr
    zenoh_logs()
    try:
        with cpu_latency_request(getattr(settings, "cpu_latency_us", None)):  # a bus service's option
            status = run(settings, stop)
        log.info("stopped (status %d)", status)
        return status
    except TimeoutError as exc:
        log.error("%s", exc)
        return 3
    except (EtdeepcError, OSError) as exc:  # OSError: e.g. an output path it may not write
        log.error("%s", exc)
        return 2


def make_dir(path: Path, field: str) -> None:
    """Create the directory ``path`` (and its parents) a service writes into, or raise an
    :class:`InputError` naming ``field``: it is a file, or it may not be created."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(field, f"{path}: a file is in the way of this directory") from None
    except OSError as exc:
        raise InputError(field, f"{path}: cannot create this directory ({exc.strerror or exc})") from None


def settle_heap() -> None:
    """Collect garbage now and move every surviving object to the permanent generation (``gc.freeze``).

    A service's start-up leaves some 10^5 objects tracked by the collector (numpy, scipy, pydantic,
    Zenoh, torch). Left alone, the collector's occasional full pass walks all of them, which takes
    20-80 ms on the step it happens to fall on. Frozen objects are still freed by reference
    counting; one that later ends up in an unreachable cycle is never freed, a small price for
    objects that mostly live as long as the service.
    """
    gc.collect()
    gc.freeze()


def declare_ready(bus: Bus, settings: ServiceSettings) -> None:
    """End of a service's start-up: settle the heap (unless ``freeze_heap`` is off), then declare
    the liveliness token (after everything else is declared)."""
    if settings.freeze_heap:
        settle_heap()
    bus.declare_alive()


def answer_requests(server: Server, handle: Callable[[Request], None], stop: threading.Event) -> None:
    """Serve ``server`` until ``stop``: each request goes to ``handle``; its errors become typed error
    replies, and are logged and published on the service's ``error`` key as a rejected input is."""
    while not stop.is_set():
        request = server.next(POLL_S)
        if request is None:
            continue
        try:
            handle(request)
        except InputError as exc:
            server.bus.report(exc, server.key, "input")
            request.fail("input", str(exc), exc.field)
        except SolverError as exc:
            server.bus.report(exc, server.key, "solver")
            request.fail("solver", str(exc))
        except EtdeepcError as exc:
            server.bus.report(exc, server.key, "internal")
            request.fail("internal", str(exc))
        except Exception as exc:  # a bug must not take the service down; it is logged with its trace
            log.exception("request on %s failed", server.key)
            request.fail("internal", f"{type(exc).__name__}: {exc}")


def serve_in_thread(server: Server, handle: Callable[[Request], None], stop: threading.Event) -> threading.Thread:
    """:func:`answer_requests` in a daemon thread (started)."""
    thread = threading.Thread(target=answer_requests, args=(server, handle, stop), daemon=True,
                              name=f"serve {server.key}")
    thread.start()
    return thread
