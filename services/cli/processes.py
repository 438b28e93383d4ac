"""Child processes of ``etdeepc up`` and the benchmarks: started, watched, and always stopped.

Each child gets its own session (a Ctrl-C reaches only the parent, which then stops the children
in order) and, on Linux, a parent-death signal, so even a parent killed outright leaves nothing
running. Output goes to one log file per child.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from shared.errors import EtdeepcError

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1
_stopping = 0  # groups stopping their children right now (signal handlers read it)


def _libc_prctl():
    """libc's ``prctl``, looked up in the parent: the child, forked from a process that runs
    Zenoh's threads, must not load libraries between fork and exec."""
    with contextlib.suppress(OSError, AttributeError):  # elsewhere the parent's own clean-up still applies
        return ctypes.CDLL(None, use_errno=True).prctl
    return None


_PRCTL = _libc_prctl() if sys.platform.startswith("linux") else None


def _die_with_parent() -> None:  # runs in the child between fork and exec
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def die_with(parent: int) -> None:
    """Linux: have the kernel send this process SIGTERM when ``parent`` (its parent's pid) dies; if the
    parent died before the request was made, now. Elsewhere nothing (the parent's own clean-up applies)."""
    if _PRCTL is None:
        return
    _die_with_parent()
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, unwinding like Ctrl-C; the command line exits with 143 (128 + SIGTERM) for it."""


def sigterm_as_interrupt(_signum: int, _frame: object) -> None:
    """SIGTERM handler for the parent of a group: a :class:`Terminated` (a KeyboardInterrupt), which
    stops the children, except while a group is stopping them already (it would only cut their
    grace short, e.g. the recorder's finishing of its file)."""
    if not _stopping:
        raise Terminated


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Inside the block SIGTERM is :func:`sigterm_as_interrupt`, so it unwinds like Ctrl-C (and stops
    the children on its way out); the previous handler is back afterwards."""
    previous = signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class ChildExitedError(EtdeepcError):
    """A child process ended while it should be running."""


class ProcessGroup:
    """Named child processes; use as a context manager (leaving it stops every child).

    Args:
        log_dir: where ``<name>.log`` files go.
        grace_s: how long a child may take after SIGTERM before it is killed.
        stop_order: the children stopped first, in this order, whenever the group stops (on
            success, error or interruption alike); the rest follow.
    """

    def __init__(self, log_dir: Path, grace_s: float = 10.0, stop_order: list[str] | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.grace_s = grace_s
        self.stop_order = list(stop_order or [])
        self.children: dict[str, subprocess.Popen] = {}
        self.exit_codes: dict[str, int] = {}

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop_all()

    def start(self, name: str, module: str, args: list[str], cwd: Path | None = None) -> subprocess.Popen:
        """``python -m <module> <args>`` as child ``name``."""
        with (self.log_dir / f"{name}.log").open("w") as out:
            child = subprocess.Popen([sys.executable, "-m", module, *args], stdout=out, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, cwd=cwd, start_new_session=True,
                                     preexec_fn=_die_with_parent if _PRCTL is not None else None)
        self.children[name] = child
        log.debug("started %s (pid %d)", name, child.pid)
        return child

    def check(self) -> None:
        """Raise :class:`ChildExitedError` if any child has ended, with the end of its log."""
        for name, child in self.children.items():
            code = child.poll()
            if code is not None:
                raise ChildExitedError(f"{name} exited with status {code}:\n{self.log_tail(name)}")

    def log_tail(self, name: str, lines: int = 15) -> str:
        """The last lines of a child's log."""
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""

    def stop(self, name: str) -> int:
        """SIGTERM, wait up to ``grace_s``, then SIGKILL; returns the exit status.

        The child is forgotten only once it has ended: interrupted while waiting (a second Ctrl-C),
        it is killed on the way out.
        """
        child = self.children[name]
        try:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
                try:
                    child.wait(self.grace_s)
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop within %.0f s: killing it (its stacks are in %s)", name,
                                self.grace_s, self.log_dir / f"{name}.log")
                    child.send_signal(signal.SIGUSR1)  # services dump every thread's stack on SIGUSR1
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        child.wait(0.5)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            del self.children[name]
        self.exit_codes[name] = child.returncode
        return child.returncode

    def stop_all(self) -> dict[str, int]:
        """Stop the children of ``stop_order`` first, in that order, then the rest; interrupted (a
        second Ctrl-C), kill every child still running, then re-raise."""
        global _stopping
        _stopping += 1
        try:
            for name in [*self.stop_order, *list(self.children)]:
                if name in self.children:
                    self.stop(name)
        except BaseException:
            for name, child in list(self.children.items()):
                child.kill()
                child.wait()
                self.exit_codes[name] = child.returncode
                del self.children[name]
            raise
        finally:
            _stopping -= 1
        return dict(self.exit_codes)
