"""UDP sockets served by one background thread: the life that the NatNet reader and twin share.

:class:`UdpThread` is a context manager: ``__enter__`` opens the sockets (a subclass's
:meth:`UdpThread._open`, which may also talk over them first), then starts the thread
(:meth:`UdpThread._serve`); ``close`` stops the thread and closes the sockets.
"""

from __future__ import annotations

import socket
import threading
from abc import ABC, abstractmethod
from typing import Self

JOIN_S = 5.0  # how long close waits for the thread, s


class UdpThread(ABC):
    """A command socket and, when there is one, a data socket, served by a daemon thread.

    Args:
        thread_name: name of the thread (as logs and stack dumps show it).

    A subclass opens ``_command`` (and ``_data``) in :meth:`_open` and serves them in :meth:`_serve`
    until ``_stop`` is set, looking at least every 0.1 s.
    """

    def __init__(self, thread_name: str) -> None:
        self._thread_name = thread_name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._command: socket.socket | None = None
        self._data: socket.socket | None = None

    def __enter__(self) -> Self:
        try:
            self._open()
        except BaseException:  # what was opened is closed, whatever ended the opening
            self.close()
            raise
        self._thread = threading.Thread(target=self._serve, daemon=True, name=self._thread_name)
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread (waiting up to JOIN_S s) and close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_S)
        for sock in (self._command, self._data):
            if sock is not None:
                sock.close()

    @abstractmethod
    def _open(self) -> None:
        """Open ``_command`` (and ``_data``) before the thread starts; raise if they cannot be."""

    @abstractmethod
    def _serve(self) -> None:
        """The thread: serve the sockets until ``_stop`` is set."""
