"""MCAP recordings of the bus, written (one channel per key, JSON messages, JSON-schema schemas)
and summarised; :mod:`shared.recording_read` reads them.

The writer keeps chunks small and flushes on demand, so a recorder that is killed loses at most
its last chunk. Foxglove opens the files directly (``json`` messages with ``jsonschema`` schemas).
"""


from __future__ import annotations

import collections
import json
import os
from pathlib import Path

from mcap.writer import CompressionType, Writer

import shared
from shared.codec import MessageError, decode, encoding_of, json_schema
from shared.messages import EpisodeSummary, Message, TriggerDecision
from shared.recording_read import RecordedMessage, Recording
from shared.topics import UnknownKeyError, model_for_key

PROFILE = ""  # plain JSON channels (no ROS profile)
LIBRARY = f"etdeepc {shared.__version__}"


class RecordingWriter:
    """Append bus messages to an MCAP file.

    Args:
        path: the .mcap file, created with its parents (:class:`FileExistsError` if it exists: a
            recording is never overwritten, not even by a writer started at the same moment).
        chunk_size_bytes: chunk size; small chunks bound what a crash loses.
        metadata: string pairs stored as the file's ``etdeepc`` metadata record.
    """

    def __init__(self, path: Path, chunk_size_bytes: int = 32 * 1024, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("xb")
        self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("etdeepc", metadata)
        self._writer.flush()  # header and metadata on disk at once: a recorder killed early leaves a readable file
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: collections.Counter[str] = collections.Counter()
        self.closed = False

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            model = model_for_key(key)  # raises UnknownKeyError for a key no model describes
            schema = self._schemas.get(model.__name__)
            if schema is None:
                schema = self._writer.register_schema(model.__name__, "jsonschema", json_schema(model))
                self._schemas[model.__name__] = schema
            channel = self._writer.register_channel(key, "json", schema, {"encoding": encoding_of(model)})
            self._channels[key] = channel
        return channel

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one message received on ``key`` at ``log_time_ns``."""
        channel = self._channel(key)
        self._writer.add_message(channel, log_time_ns, payload, log_time_ns if publish_time_ns is None
                                 else publish_time_ns, self.counts[key])
        self.counts[key] += 1

    def flush(self) -> None:
        """Close the open chunk and push it to the file."""
        self._writer.flush()

    def on_disk(self) -> bool:
        """Whether ``path`` still names the file being written (not removed, not replaced)."""
        try:
            named, written = os.stat(self.path), os.fstat(self._file.fileno())
        except (FileNotFoundError, ValueError):  # removed, or already closed
            return False
        return (named.st_dev, named.st_ino) == (written.st_dev, written.st_ino)

    def close(self) -> None:
        """Write the summary and footer, close the file (idempotent)."""
        if not self.closed:
            self._writer.finish()
            self._file.close()
            self.closed = True


class Tally:
    """What :func:`summarize` counts, one message at a time: give :meth:`add` to
    :func:`shared.recording_read.read_recording` as ``keep`` and no message is held.

    Attributes:
        per_key: messages per key.
        undecodable: per key, messages that are not a valid message of their key's model (as the
            recorder checked them before writing: strictly): damaged payloads. Keys without a model
            are not counted.
        unverified: per key, messages from chunks that fail their CRC check.
        start_ns, end_ns: the earliest and latest log time, ns (None before the first message).
        episodes: ids of the episodes with a decision, in order of appearance.
        summarised: ids of the episodes with a summary.
    """

    def __init__(self) -> None:
        self.per_key: collections.Counter[str] = collections.Counter()
        self.undecodable: collections.Counter[str] = collections.Counter()
        self.unverified: collections.Counter[str] = collections.Counter()
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.episodes: dict[int, None] = {}
        self.summarised: set[int] = set()

    def add(self, message: RecordedMessage) -> None:
        """Count ``message``."""
        self.per_key[message.key] += 1
        self.unverified[message.key] += not message.intact
        t = message.log_time_ns
        self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
        self.end_ns = t if self.end_ns is None else max(self.end_ns, t)
        decoded = self._decoded(message)
        if isinstance(decoded, TriggerDecision):
            self.episodes.setdefault(decoded.episode)
        elif isinstance(decoded, EpisodeSummary):
            self.summarised.add(decoded.episode)

    def _decoded(self, message: RecordedMessage) -> Message | None:
        """The message as its key's model (strictly, else counted undecodable and read as the agent's
        messages are read elsewhere, with coercion); None for a key without a model or a payload
        that does not decode."""
        try:
            model = model_for_key(message.key)
        except UnknownKeyError:
            return None
        try:
            return decode(model, message.data, message.key, message.encoding, strict=True)
        except MessageError:
            self.undecodable[message.key] += 1
        try:
            return decode(model, message.data, message.key, message.encoding)
        except MessageError:
            return None

    def unsummarised(self) -> list[int]:
        """The episodes with a decision but no summary: the agent (or the recording) stopped during them."""
        return [e for e in self.episodes if e not in self.summarised]


def decoded_metadata(recording: Recording) -> dict[str, dict[str, object]]:
    """The metadata records, each value that holds a JSON object or array decoded (MCAP metadata
    values are strings, so the recorder stores nested values, e.g. ``versions``, as JSON)."""
    def value(text: str) -> object:
        if text[:1] in ("{", "["):
            try:
                return json.loads(text)
            except ValueError:
                pass
        return text

    return {name: {key: value(text) for key, text in record.items()} for name, record in recording.metadata.items()}


def summarize(recording: Recording, tally: Tally | None = None) -> dict[str, object]:
    """Messages per key, time span, completeness and damage of a recording (``tally``: its
    messages counted as they were read, when ``recording`` does not hold them).

    ``complete`` is True only for a finished, undamaged file whose every message decodes;
    ``missing`` (None when the file has no intact statistics) counts per key the messages the
    file's statistics hold that were not read; ``undecodable`` the messages read whose payload
    is not a valid message of their key; ``unverified`` the messages read from chunks that fail
    their CRC check (they may decode and still differ from what was written).
    """
    if tally is None:
        tally = Tally()
        for message in recording.messages:
            tally.add(message)
    start, end = tally.start_ns, tally.end_ns
    bad = dict(sorted((+tally.undecodable).items()))
    return {
        "path": str(recording.path),
        "complete": recording.complete and not bad,
        "finished": recording.finished,
        "messages": tally.per_key.total(),
        "per_key": dict(sorted(tally.per_key.items())),
        "undecodable": bad,
        "unverified": dict(sorted((+tally.unverified).items())),
        "missing": recording.missing(tally.per_key),
        "damaged": [str(d) for d in recording.damage],
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None else 0.0,
    }
