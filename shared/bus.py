"""The bus adapter (with :mod:`shared.bus_query` and :mod:`shared.bus_session`, the only code in ``shared``
that imports zenoh).

A :class:`Bus` is one Zenoh session of one service, opened from :class:`BusConfig`, with typed
helpers for the keys of :mod:`shared.topics`: publishers, subscriptions (latest-value or FIFO),
queryables and queriers, liveliness tokens for readiness. Zenoh callbacks only hand samples to a
:mod:`shared.channels` channel; decoding happens in the service's thread, where a payload that
fails validation becomes a :class:`shared.codec.MessageError` that is logged and published on the
service's ``<service>/error`` key, never an exception that stops the service. Queryables and
queriers (:class:`Server`, :class:`Client`) live in :mod:`shared.bus_query`, the opening of a
session in :mod:`shared.bus_session`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Generic, TypeVar

import zenoh

from shared.bus_config import BusConfig
from shared.bus_query import Client, Request, Server, reply_error, wait_matched, zenoh_encoding
from shared.bus_session import BusError, open_session, zenoh_config
from shared.channels import Channel, FifoChannel, LatestChannel
from shared.codec import MessageError, decode, encode
from shared.messages import Message, ReportKind, ServiceError
from shared.topics import ALONE, ERRORS, QueryTopic, Topic, alive_key, alive_pattern, service_of_alive_key

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)
Q = TypeVar("Q", bound=Message)
R = TypeVar("R", bound=Message)
Raw = tuple[str, bytes, str, int]  # key, payload, encoding, receive time (ns since the epoch)


def _raw(sample: zenoh.Sample) -> Raw:
    return str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns()


class Publisher(Generic[M]):
    """Typed publisher of one key."""

    def __init__(self, session: zenoh.Session, topic: Topic[M], key: str, express: bool, block: bool) -> None:
        self.topic, self.key = topic, key
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pub = session.declare_publisher(key, encoding=zenoh_encoding(topic.model), express=express,
                                              congestion_control=congestion)

    def put(self, message: M) -> None:
        """Publish ``message`` (must be the topic's model)."""
        if type(message) is not self.topic.model:
            raise TypeError(f"{self.key} carries {self.topic.model.__name__}, not {type(message).__name__}")
        self._pub.put(encode(message))

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Until a matching subscriber is known (a fresh session drops puts nobody is known to want)."""
        return wait_matched(self._pub, timeout_s)


class RawPublisher:
    """Publishes recorded payloads verbatim (replay)."""

    def __init__(self, session: zenoh.Session, key: str, block: bool = True) -> None:
        self.key = key
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pub = session.declare_publisher(key, congestion_control=congestion)

    def put(self, payload: bytes, encoding: str) -> None:
        """Publish ``payload`` with its original encoding."""
        self._pub.put(payload, encoding=encoding)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Until a matching subscriber is known."""
        return wait_matched(self._pub, timeout_s)


class Subscription(Generic[M]):
    """Typed subscription: samples wait in ``channel``; :meth:`recv` decodes them."""

    def __init__(self, bus: Bus, model: type[M], key_expr: str, channel: Channel) -> None:
        self.bus, self.model, self.key_expr, self.channel = bus, model, key_expr, channel
        self.invalid = 0
        self._sub = bus.session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.channel.put(_raw(sample))

    def recv(self, timeout_s: float | None) -> M | None:
        """The next valid message within ``timeout_s`` (None: wait forever), else None."""
        return self.recv_where(None, timeout_s)

    def recv_where(self, accept: Callable[[M], bool] | None, timeout_s: float | None) -> M | None:
        """The next valid message for which ``accept`` holds; others are skipped."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self.channel.get(remaining)
            if item is None:
                return None
            key, payload, encoding, _ = item
            try:
                message = decode(self.model, payload, key, encoding)
            except MessageError as exc:
                self.invalid += 1
                self.bus.report(exc, key, "invalid_message")
                continue
            if accept is None or accept(message):
                return message

    def close(self) -> None:
        """Stop receiving."""
        self._sub.undeclare()


class Bus:
    """One service's Zenoh session. Use as a context manager; :meth:`close` undeclares everything."""

    def __init__(self, config: BusConfig, service: str) -> None:
        self.config, self.service, self.arm_id = config, service, config.arm_id
        self.session = open_session(config, service)
        self._error_key = ERRORS[service].key(self.arm_id)
        self._errors = Publisher(self.session, ERRORS[service], self._error_key, express=False, block=False)
        self._tokens: list[zenoh.LivelinessToken] = []

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def key(self, topic: Topic | QueryTopic) -> str:
        """The concrete key of ``topic`` for this bus's arm."""
        return topic.key(self.arm_id)

    def publisher(self, topic: Topic[M], *, express: bool = True, block: bool = True) -> Publisher[M]:
        """Declare a typed publisher.

        ``express`` sends each message at once (no batching). ``block`` (default) makes a congested
        link slow the publisher down instead of dropping the message: a lockstep loop cannot lose a
        command or a pose (Zenoh's default drops a message its queue cannot take within ~1 ms).
        """
        return Publisher(self.session, topic, self.key(topic), express, block)

    def raw_publisher(self, key: str, block: bool = True) -> RawPublisher:
        """Declare a publisher of recorded payloads on ``key``."""
        return RawPublisher(self.session, key, block)

    def latest(self, topic: Topic[M]) -> Subscription[M]:
        """Subscribe keeping only the newest message (control inputs)."""
        return Subscription(self, topic.model, self.key(topic), LatestChannel())

    def fifo(self, topic: Topic[M], limit: int | None = None) -> Subscription[M]:
        """Subscribe keeping every message in order (with ``limit``, the newest ``limit`` of them)."""
        return Subscription(self, topic.model, self.key(topic), FifoChannel(limit))

    def subscribe_raw(self, key_expr: str, channel: Channel) -> zenoh.Subscriber:
        """Hand every sample matching ``key_expr`` to ``channel`` as :data:`Raw` tuples."""
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                channel.put(_raw(sample))
        return self.session.declare_subscriber(key_expr, on_sample)

    def serve(self, topic: QueryTopic[Q, R]) -> Server[Q, R]:
        """Declare a queryable; take its requests with :meth:`Server.next`."""
        return Server(self, topic)

    def client(self, topic: QueryTopic[Q, R], timeout_s: float, every_replica: bool = False) -> Client[Q, R]:
        """Declare a querier with deadline ``timeout_s``."""
        return Client(self, topic, timeout_s, every_replica)

    def declare_alive(self) -> None:
        """Declare this service's liveliness token (after everything else is declared).

        A service of which an arm has one at a time (:data:`shared.topics.ALONE`) raises
        :class:`BusError` instead while another one's token is alive on its arm. The check is
        best-effort: two started within the few milliseconds a token takes to reach the router
        both pass it; a token whose process froze (not died) lingers for Zenoh's lease, about 10 s.
        """
        if self.service in ALONE and self.service in self.alive():
            raise BusError(self.service, f"another {self.service} is alive on arm {self.arm_id}: a second one "
                                         f"would {ALONE[self.service]}; stop that one first, or give this one "
                                         "another --arm-id")
        self._tokens.append(self.session.liveliness().declare_token(alive_key(self.service, self.arm_id)))

    def wait_alive(self, services: Iterable[str], timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Block until every named service has its token; raises TimeoutError naming the missing ones.

        Returns False (and stops waiting within 0.1 s) when ``stop`` is set first, else True.
        """
        wanted, present, cond = set(services), set(), threading.Condition()
        sub = self._watch_tokens(present, cond)
        try:
            deadline = time.monotonic() + timeout_s
            with cond:
                while not wanted <= present:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    if stop is not None and stop.is_set():
                        return False
                    cond.wait(min(left, 0.1) if stop is not None else left)
                ready, missing = wanted <= present, sorted(wanted - present)
        finally:
            sub.undeclare()
        if not ready:
            raise TimeoutError(f"not alive after {timeout_s:g} s: {', '.join(missing)}")
        return True

    def alive(self, settle_s: float = 0.3) -> set[str]:
        """Names of the services whose tokens are present: what a liveliness subscriber's history and
        updates show over ``settle_s`` (the history comes within milliseconds on a quiet host).

        Not a liveliness query: on a client session one came back empty at once, with tokens
        present, in about one of ten tries (Zenoh 1.10); the subscriber's history missed none.
        """
        present: set[str] = set()
        cond = threading.Condition()
        sub = self._watch_tokens(present, cond)
        try:
            time.sleep(settle_s)
        finally:
            sub.undeclare()
        with cond:
            return set(present)

    def _watch_tokens(self, present: set[str], cond: threading.Condition) -> zenoh.Subscriber:
        """A liveliness subscriber (with history) keeping ``present`` the set of services whose tokens
        are alive on this arm, under ``cond``, which it notifies on every change."""
        def on_token(sample: zenoh.Sample) -> None:
            name = service_of_alive_key(str(sample.key_expr))
            with cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    present.add(name)
                else:
                    present.discard(name)
                cond.notify_all()

        return self.session.liveliness().declare_subscriber(alive_pattern(self.arm_id), on_token, history=True)

    def report(self, error: Exception, key: str, kind: ReportKind) -> None:
        """Log a rejected input and publish it on ``<service>/error``; never raises."""
        log.warning("%s rejected input on %s: %s", self.service, key, error)
        try:
            self._errors.put(ServiceError(service=self.service, key=key, kind=kind, message=str(error)))
        except zenoh.ZError as exc:
            log.debug("could not publish the error report: %s", exc)

    def close(self) -> None:
        """Undeclare the tokens and close the session (idempotent)."""
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()
        if not self.session.is_closed():
            self.session.close()


def open_bus(config: BusConfig, service: str) -> Bus:
    """Open ``service``'s session (``config`` may be a service's settings object)."""
    return Bus(config.bus_config(), service)


__all__ = ["Bus", "BusError", "Client", "Publisher", "Raw", "RawPublisher", "Request", "Server", "Subscription",
           "open_bus", "reply_error", "zenoh_config"]
