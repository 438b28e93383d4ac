"""Opening a Zenoh session from :class:`BusConfig`: the Zenoh configuration, the thread pools of the
first session of a process, and an error that says where the session was to connect. Part of the
bus adapter (:mod:`shared.bus`)."""

from __future__ import annotations

import os
import re
import sys

import zenoh

from shared.bus_config import RUNTIME_ENV, BusConfig
from shared.errors import EtdeepcError


class BusError(EtdeepcError):
    """The session could not be opened (no router at the endpoints, unreadable Zenoh config).

    Attributes:
        reason: the message without the service's name in front.
    """

    def __init__(self, service: str, reason: str) -> None:
        super().__init__(f"{service}: {reason}")
        self.reason = reason


_RUST_LOCATION = re.compile(r" at [^ ]+\.rs:\d+\.?")


def _plain(exc: zenoh.ZError) -> str:
    """Zenoh's message without the places in its Rust sources (`` at .../file.rs:123``)."""
    return _RUST_LOCATION.sub("", str(exc))


def checked_key_expr(expr: str) -> str:
    """``expr`` if Zenoh takes it as a key expression in canonical form; a ValueError in Zenoh's
    words otherwise (for a settings validator)."""
    try:
        zenoh.KeyExpr(expr)
    except zenoh.ZError as exc:
        raise ValueError(_plain(exc)) from None
    return expr


def zenoh_config(config: BusConfig) -> zenoh.Config:
    """The Zenoh configuration of ``config`` (file first, then the typed options)."""
    zconf = zenoh.Config.from_file(str(config.zenoh_config)) if config.zenoh_config else zenoh.Config()
    for path, value in config.zenoh_entries().items():
        zconf.insert_json5(path, value)
    return zconf


def _where(config: BusConfig) -> str:
    """Which endpoints a session was opened with, in words (the file's, when the options left them to it)."""
    option = "listen" if config.mode == "router" else "connect"
    endpoints = config.listen if option == "listen" else config.connect
    if config.zenoh_config is not None and option not in config.model_fields_set:
        return f"with the {option} endpoints of {config.zenoh_config}"
    return f"{'listening on' if option == 'listen' else 'connecting to'} {endpoints}"


def zenoh_logs(default_level: str = "error") -> None:
    """Have Zenoh write its own log lines (to stdout) at ``default_level`` and above, or as
    ``RUST_LOG`` says: a closed link or a lost router is logged where it happens. Once per process,
    before its first session; only for a process whose stdout is a log (a service, not a command).

    Zenoh colours its lines; when stdout is no terminal (a log file, a container's log) they come
    plain, unless ``NO_COLOR`` is set otherwise already."""
    plain = not sys.stdout.isatty() and "NO_COLOR" not in os.environ
    if plain:
        os.environ["NO_COLOR"] = "1"  # read once, when the log starts
    try:
        zenoh.init_log_from_env_or(default_level)
    finally:
        if plain:
            del os.environ["NO_COLOR"]  # child processes decide for themselves


_runtime_started = False  # Zenoh reads ZENOH_RUNTIME once, when the first session of the process starts


def open_session(config: BusConfig, service: str) -> zenoh.Session:
    """``service``'s session as ``config`` says; :class:`BusError` (where it was to connect, and
    Zenoh's reason) when it cannot be opened.

    The first session of the process sizes Zenoh's thread pools with ``config.runtime_spec()``
    (unless ZENOH_RUNTIME is set); the variable is removed again, so child processes size their own.
    """
    global _runtime_started
    runtime = config.runtime_spec()
    try:
        if runtime is None or _runtime_started or RUNTIME_ENV in os.environ:
            session = zenoh.open(zenoh_config(config))
        else:
            os.environ[RUNTIME_ENV] = runtime
            try:
                session = zenoh.open(zenoh_config(config))
            finally:
                del os.environ[RUNTIME_ENV]
    except zenoh.ZError as exc:
        raise BusError(service, f"cannot open a {config.mode} session {_where(config)}: {_plain(exc)}") from None
    _runtime_started = True
    return session
