"""Hand-over channels between a transport callback and a service thread, with timeouts.

The callback side (``put``) never blocks, so a Zenoh callback only hands the sample over; the
service side (``get``) waits with a timeout, so a service loop can notice a stop request.
:class:`LatestChannel` keeps only the newest item (control inputs), :class:`FifoChannel` keeps
all of them in order, or the newest ``limit`` (recorder, lockstep commands and poses).
"""

from __future__ import annotations

import collections
import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestChannel(Generic[T]):
    """Latest value wins: ``get`` returns the newest item not yet taken."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._full = False
        self.received = 0
        self.overwritten = 0

    def put(self, item: T) -> None:
        """Store ``item`` (replacing an untaken older one) and wake a waiting reader."""
        with self._cond:
            self.overwritten += self._full
            self._item, self._full = item, True
            self.received += 1
            self._cond.notify()

    def get(self, timeout_s: float | None) -> T | None:
        """The newest untaken item, waiting up to ``timeout_s`` (None: forever); None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._full, timeout_s):
                return None
            item, self._item, self._full = self._item, None, False
            return item


class FifoChannel(Generic[T]):
    """Every item in arrival order; unbounded, or the newest ``limit`` (the oldest are dropped).

    Built on a condition variable rather than ``queue.SimpleQueue``: in CPython 3.11 a signal that
    interrupts ``SimpleQueue.get(timeout=...)`` just before its deadline makes it wait forever
    (a negative remaining timeout means "block"), which would hang a service's main thread on SIGTERM.
    """

    def __init__(self, limit: int | None = None) -> None:
        self._cond = threading.Condition()
        self._items: collections.deque[T] = collections.deque(maxlen=limit)
        self.received = 0

    def put(self, item: T) -> None:
        """Append ``item`` and wake a waiting reader."""
        with self._cond:
            self._items.append(item)
            self.received += 1
            self._cond.notify()

    def get(self, timeout_s: float | None) -> T | None:
        """The oldest item, waiting up to ``timeout_s`` (0: do not wait; None: forever); None when there is none."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items, timeout_s):
                return None
            return self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)


Channel = LatestChannel | FifoChannel
