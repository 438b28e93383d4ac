"""Queries over the bus: the queryable side (:class:`Server`, :class:`Request`) and the querier
side (:class:`Client`). Part of the bus adapter; :class:`shared.bus.Bus` hands these out.

A query waits in a FIFO until the service thread takes it; a malformed request gets a typed
``invalid_request`` error reply and never reaches the service's handler.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from typing import TYPE_CHECKING, Generic, TypeVar

import zenoh

from shared.channels import FifoChannel
from shared.codec import MessageError, RemoteError, decode, encode, encoding_of
from shared.errors import EtdeepcError
from shared.messages import ErrorKind, ErrorReply, Message
from shared.topics import QueryTopic

if TYPE_CHECKING:
    from shared.bus import Bus

Q = TypeVar("Q", bound=Message)
R = TypeVar("R", bound=Message)
log = logging.getLogger(__name__)
_ZENOH_TIMEOUT = b"Timeout"  # payload of the error reply Zenoh makes up when a query's deadline passes


@functools.cache
def zenoh_encoding(model: type[Message]) -> zenoh.Encoding:
    """The Zenoh encoding object of a model, built once (parsing the string costs on every call)."""
    return zenoh.Encoding(encoding_of(model))


def wait_matched(entity: zenoh.Publisher | zenoh.Querier, timeout_s: float) -> bool:
    """Until the session knows a matching subscriber (publisher) or queryable (querier), or ``timeout_s``."""
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        status = entity.matching_status  # a MatchingStatus object on publishers (the type stub says bool)
        return bool(getattr(status, "matching", status)) or matched.wait(timeout_s)
    finally:
        listener.undeclare()


class DeadlineError(TimeoutError):
    """A query's deadline passed before a reply came (not: no queryable was there to answer)."""


class Request(Generic[Q, R]):
    """One decoded query, to be answered once with :meth:`reply` or :meth:`fail`."""

    def __init__(self, query: zenoh.Query, key: zenoh.KeyExpr, message: Q, reply_model: type[R],
                 received_s: float) -> None:
        self._query, self.key, self.message, self._reply_model = query, key, message, reply_model
        self.received_s = received_s  # when the query reached this process, time.monotonic() s
        self.answered = False

    def waited_s(self) -> float:
        """Seconds since the query reached this process, queueing included."""
        return time.monotonic() - self.received_s

    def reply(self, reply: R) -> None:
        """Answer with the reply model."""
        if type(reply) is not self._reply_model:
            raise TypeError(f"{self.key} replies {self._reply_model.__name__}, not {type(reply).__name__}")
        with self._query as query:
            query.reply(self.key, encode(reply), encoding=zenoh_encoding(self._reply_model))
        self.answered = True

    def fail(self, kind: ErrorKind, message: str, field: str | None = None) -> None:
        """Answer with a typed :class:`ErrorReply`; after an answer (a handler that failed once it had
        replied) the error is only logged, the query being finished."""
        if self.answered:
            log.error("%s: %s error after the reply was sent: %s", self.key, kind, message)
            return
        reply_error(self._query, ErrorReply(kind=kind, field=field, message=message))
        self.answered = True


def reply_error(query: zenoh.Query, error: ErrorReply) -> None:
    """Send ``error`` as the error reply of ``query`` and finalise the query."""
    with query:
        query.reply_err(encode(error), encoding=zenoh_encoding(ErrorReply))


class Server(Generic[Q, R]):
    """A queryable whose queries wait in a FIFO; :meth:`next` decodes them in the service thread."""

    def __init__(self, bus: Bus, topic: QueryTopic[Q, R]) -> None:
        self.bus, self.topic, self.key = bus, topic, topic.key(bus.arm_id)
        self._key_expr = zenoh.KeyExpr(self.key)
        self.channel: FifoChannel[tuple[zenoh.Query, float]] = FifoChannel()  # (query, its arrival: monotonic s)
        self._queryable = bus.session.declare_queryable(self.key, self._arrived)

    def _arrived(self, query: zenoh.Query) -> None:
        self.channel.put((query, time.monotonic()))

    def next(self, timeout_s: float | None) -> Request[Q, R] | None:
        """The next well-formed request within ``timeout_s``; malformed ones get an error reply."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self.channel.get(remaining)
            if item is None:
                return None
            query, received_s = item
            payload = query.payload
            encoding = str(query.encoding) if query.encoding is not None else None
            try:
                message = decode(self.topic.request, payload.to_bytes() if payload else b"", self.key, encoding)
            except MessageError as exc:
                self.bus.report(exc, self.key, "invalid_request")
                reply_error(query, ErrorReply(kind="invalid_request", field=exc.field, message=str(exc)))
                continue
            return Request(query, self._key_expr, message, self.topic.reply, received_s)


class Client(Generic[Q, R]):
    """Queries one queryable key with a fixed deadline.

    Every queryable on the key gets the query and :meth:`call` takes the first reply (no
    consolidation): with several replicas the fastest answers, and a slow or hung one costs
    nothing. Queries are sent with congestion control DROP: the router drops a query a frozen
    replica's full link cannot take, instead of holding back everything behind it (a query lost
    so is a timeout to the caller, which the loop handles by keeping its plan).

    :meth:`call` returns the reply model or raises :class:`TimeoutError` (no queryable, or none
    answered within the deadline), :class:`RemoteError` (typed error reply) or
    :class:`MessageError` (a reply that is not the reply model).
    """

    def __init__(self, bus: Bus, topic: QueryTopic[Q, R], timeout_s: float, every_replica: bool = False) -> None:
        self.topic, self.key, self.timeout_s = topic, topic.key(bus.arm_id), timeout_s
        if every_replica:  # all queryables, and no consolidation: replicas answer on the same key
            self._querier = bus.session.declare_querier(self.key, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                                                        consolidation=zenoh.ConsolidationMode.NONE,
                                                        congestion_control=zenoh.CongestionControl.DROP)
        else:
            self._querier = bus.session.declare_querier(self.key, timeout=timeout_s, express=True,
                                                        consolidation=zenoh.ConsolidationMode.NONE,
                                                        congestion_control=zenoh.CongestionControl.DROP)

    def wait_for_server(self, timeout_s: float) -> bool:
        """Until a queryable on the key is known to this session (a service's liveliness token can
        arrive before its queryable is known to a client session); False after ``timeout_s``."""
        return wait_matched(self._querier, timeout_s)

    def call(self, request: Q) -> R:
        """Send ``request`` and return the first reply."""
        replies = self._querier.get(payload=encode(request), encoding=zenoh_encoding(type(request)))
        try:
            reply = replies.recv()
        except zenoh.ZError:
            raise TimeoutError(f"{self.key}: no queryable answered") from None
        return self._result(reply)

    def call_all(self, request: Q) -> list[R | EtdeepcError | TimeoutError]:
        """Every reply (use with ``every_replica=True``), each a reply model or the error it stands for."""
        results: list[R | EtdeepcError | TimeoutError] = []
        for reply in self._querier.get(payload=encode(request), encoding=zenoh_encoding(type(request))):
            try:
                results.append(self._result(reply))
            except (EtdeepcError, TimeoutError) as exc:
                results.append(exc)
        return results

    def _result(self, reply: zenoh.Reply) -> R:
        sample = reply.ok
        if sample is not None:
            return decode(self.topic.reply, sample.payload.to_bytes(), self.key, str(sample.encoding))
        error = reply.err
        payload, encoding = error.payload.to_bytes(), str(error.encoding)
        if payload == _ZENOH_TIMEOUT and ";" not in encoding:  # Zenoh's own answer when the deadline passed
            raise DeadlineError(f"{self.key}: no reply within {self.timeout_s:g} s")
        raise RemoteError(self.key, decode(ErrorReply, payload, self.key, encoding))
