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
from shared.recording_read import Recording
from shared.topics import UnknownKeyError, model_for_key

PROFILE = ""  # plain JSON channels (no ROS profile)
LIBRARY = f"etdeepc {shared.__version__}"


class RecordingWriter:
    """Append bus messages to an MCAP file.

    Args:
        path: the .mcap file (created, parents too).
        chunk_size_bytes: chunk size; small chunks bound what a crash loses.
        metadata: string pairs stored as the file's ``etdeepc`` metadata record.
    """

    def __init__(self, path: Path, chunk_size_bytes: int = 32 * 1024, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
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


def undecodable(recording: Recording) -> dict[str, int]:
    """Messages per key that are not a valid message of their key's model (as the recorder checked
    them before writing: strictly): damaged payloads. Keys without a model are not counted."""
    bad: collections.Counter[str] = collections.Counter()
    for message in recording.messages:
        try:
            model = model_for_key(message.key)
        except UnknownKeyError:
            continue
        try:
            decode(model, message.data, message.key, message.encoding, strict=True)
        except MessageError:
            bad[message.key] += 1
    return dict(sorted(bad.items()))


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


def summarize(recording: Recording) -> dict[str, object]:
    """Messages per key, time span, completeness and damage of a recording.

    ``complete`` is True only for a finished, undamaged file whose every message decodes;
    ``missing`` (None when the file has no intact statistics) counts per key the messages the
    file's statistics hold that were not read; ``undecodable`` the messages read whose payload
    is not a valid message of their key; ``unverified`` the messages read from chunks that fail
    their CRC check (they may decode and still differ from what was written).
    """
    counts = collections.Counter(m.key for m in recording.messages)
    times = [m.log_time_ns for m in recording.messages]
    bad = undecodable(recording)
    return {
        "path": str(recording.path),
        "complete": recording.complete and not bad,
        "finished": recording.finished,
        "messages": len(recording.messages),
        "per_key": dict(sorted(counts.items())),
        "undecodable": bad,
        "unverified": dict(sorted(collections.Counter(m.key for m in recording.messages if not m.intact).items())),
        "missing": recording.missing(),
        "damaged": [str(d) for d in recording.damage],
        "start_ns": min(times) if times else None,
        "end_ns": max(times) if times else None,
        "duration_s": (max(times) - min(times)) / 1e9 if times else 0.0,
    }
