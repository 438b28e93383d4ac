"""Which messages of a recording replay sends, decided one message at a time.

A :class:`Selection` holds no message: it counts what it lets through and what it leaves out,
so that both of replay's passes over a file (one to count, one to publish) apply the same rule
with memory that does not grow with the recording.
"""

from __future__ import annotations

import collections

from shared.codec import MessageError, decode
from shared.recording_read import RecordedMessage
from shared.topics import POLICY, UnknownKeyError, key_matches, topic_for_key


class Selection:
    """The messages on known keys matching ``patterns`` (with none, on every known key but
    :data:`POLICY`'s) whose payloads are valid messages of their key's model (strictly, as the
    recorder checked them), counted as :meth:`add` is given them in file order.

    Attributes:
        read: messages given to :meth:`add`.
        count: messages to replay.
        keys: the keys of the messages to replay, in order of first appearance.
        first_ns: log time of the first message to replay, ns (None before it).
        unknown: keys without a model (only those matching ``patterns``).
        held: policy announcements held back.
        undecodable: per key, payloads that are not a valid message of the key's model.
    """

    def __init__(self, patterns: list[str]) -> None:
        self.patterns = list(patterns)
        self.read = 0
        self.count = 0
        self.keys: dict[str, None] = {}
        self.first_ns: int | None = None
        self.unknown: set[str] = set()
        self.held = 0
        self.undecodable: collections.Counter[str] = collections.Counter()

    def add(self, message: RecordedMessage) -> bool:
        """Count ``message``; returns whether it is replayed."""
        self.read += 1
        if self.patterns and not any(key_matches(p, message.key) for p in self.patterns):
            return False
        try:
            topic = topic_for_key(message.key)
        except UnknownKeyError:
            self.unknown.add(message.key)
            return False
        if not self.patterns and topic is POLICY:
            self.held += 1
            return False
        try:
            decode(topic.model, message.data, message.key, message.encoding, strict=True)
        except MessageError:
            self.undecodable[message.key] += 1
            return False
        if self.first_ns is None:
            self.first_ns = message.log_time_ns
        self.count += 1
        self.keys.setdefault(message.key)
        return True
