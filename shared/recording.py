"""MCAP recordings of the bus: one channel per key, JSON messages, JSON-schema schemas.

The writer keeps chunks small and flushes on demand, so a recorder that is killed loses at most
its last chunk; the reader accepts such an unfinished file and reads every complete record.
Foxglove opens the files directly (``json`` messages with ``jsonschema`` schemas).
"""

from __future__ import annotations

import collections
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import shared
from shared.codec import encoding_of, json_schema
from shared.errors import EtdeepcError
from shared.topics import model_for_key

PROFILE = ""  # plain JSON channels (no ROS profile)
LIBRARY = f"etdeepc {shared.__version__}"

MAGIC = b"\x89MCAP0\r\n"  # the first 8 bytes of every MCAP file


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


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema: str | None
    encoding: str | None


@dataclass
class Recording:
    """Every readable message of a file, in file order; ``complete`` is False for an unfinished file."""

    path: Path
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False

    def keys(self) -> list[str]:
        """Keys in order of first appearance."""
        return list(dict.fromkeys(m.key for m in self.messages))


def _records(path: Path) -> Iterator[object]:
    with Path(path).open("rb") as handle:
        yield from StreamReader(handle, record_size_limit=1 << 30).records


def read_recording(path: Path) -> Recording:
    """Read ``path``; a truncated tail (killed recorder) ends the read without an error.

    Raises :class:`EtdeepcError` when ``path`` is missing or is not an MCAP file.
    """
    if not Path(path).is_file():
        raise EtdeepcError(f"{path}: no such recording")
    with open(path, "rb") as handle:
        if handle.read(len(MAGIC)) != MAGIC:
            raise EtdeepcError(f"{path}: not an MCAP file")
    recording = Recording(Path(path))
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str | None, str | None]] = {}
    try:
        for record in _records(path):
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id), record.metadata.get("encoding"))
            elif isinstance(record, Message):
                key, schema, encoding = channels[record.channel_id]
                recording.messages.append(RecordedMessage(key, record.log_time, record.publish_time, record.data,
                                                          schema, encoding))
            elif isinstance(record, Metadata):
                recording.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Footer):
                recording.complete = True
    except (McapError, struct.error, EOFError, ValueError, KeyError):
        recording.complete = False  # everything before the damage is kept
    return recording


def summarize(recording: Recording) -> dict[str, object]:
    """Messages per key, time span and completeness of a recording."""
    counts = collections.Counter(m.key for m in recording.messages)
    times = [m.log_time_ns for m in recording.messages]
    return {
        "path": str(recording.path),
        "complete": recording.complete,
        "messages": len(recording.messages),
        "per_key": dict(sorted(counts.items())),
        "start_ns": min(times) if times else None,
        "end_ns": max(times) if times else None,
        "duration_s": (max(times) - min(times)) / 1e9 if times else 0.0,
    }
