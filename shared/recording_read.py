"""Reading an MCAP recording of the bus: every intact message, and where the file is damaged.

A recorder that is killed leaves an unfinished file: the reader reads every complete record and
the file is just not ``finished``. A damaged file is read as far as its bytes allow: each chunk
is checked against its CRC, a broken record is skipped up to the next intact chunk, and each
damaged place becomes a :class:`Damage` saying what was lost. Damaged bytes never raise.

A reader given ``keep`` hands each message over as it is read instead of holding them all, so that
a summary of a large recording needs about as much memory as the file's size.
"""

from __future__ import annotations

import collections
import io
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Metadata, Schema, Statistics

from shared.errors import EtdeepcError
from shared.mcap_records import (
    FOOTER,
    KNOWN,
    MAGIC,
    MESSAGE,
    PARSE_ERRORS,
    RECORD,
    Damage,
    UnreadableError,
    chunk_records,
    next_intact_chunk,
    record_name,
)


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message of a recording; ``intact`` is False for one read from a chunk that fails its CRC
    check, whose bytes may differ from those written."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema: str | None
    encoding: str | None
    intact: bool = True


@dataclass
class Recording:
    """Every readable message of a file, in file order, and what could not be read.

    Attributes:
        messages: the messages read (empty when :func:`read_recording` handed them to ``keep``).
        finished: the file ends with its footer (the recorder closed it); False for a killed recorder's file.
        damage: the damaged places, in file order; every message read around them is kept.
        expected: messages per key as the file's own statistics count them (a finished file with an
            intact summary section), else None.
    """

    path: Path
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    finished: bool = False
    damage: list[Damage] = field(default_factory=list)
    expected: dict[str, int] | None = None

    @property
    def complete(self) -> bool:
        """Finished and undamaged: every record the recorder wrote was read."""
        return self.finished and not self.damage

    def missing(self, read: collections.Counter[str] | None = None) -> dict[str, int] | None:
        """Messages per key that the file's statistics count but that were not read (``read``: the
        messages read per key, when they were not kept); None when unknown."""
        if self.expected is None:
            return None
        read = read if read is not None else collections.Counter(m.key for m in self.messages)
        return {key: n - read[key] for key, n in sorted(self.expected.items()) if n > read[key]}


def read_recording(path: Path, keep: Callable[[RecordedMessage], None] | None = None) -> Recording:
    """Read ``path``: every intact message, and a :class:`Damage` for each place that is not.

    With ``keep``, each message is passed to it in file order and not stored in the recording.
    (A message read before its channel's schema record then carries ``schema=None``; the
    recorder always writes the schema first.) An error raised by ``keep`` ends the read and comes
    out as it is: it is never taken for damaged bytes.

    A truncated tail (killed recorder) ends the read without damage: the file is just not
    ``finished``. Damaged bytes never raise: a chunk that fails its CRC check is read as far as
    its records go (its payloads may be wrong: decode them), a broken record is skipped up to
    the next chunk that passes its CRC check.

    Raises :class:`EtdeepcError` when ``path`` is missing, a directory or not an MCAP file.
    """
    path = Path(path)
    if path.is_dir():
        raise EtdeepcError(f"{path}: is a directory, not a recording")
    if not path.is_file():
        raise EtdeepcError(f"{path}: no such recording")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise EtdeepcError(f"{path}: not an MCAP file")
    try:
        return _Reader(path, data, keep).read()
    except _KeepError as failed:
        error = failed.error
    raise error  # outside the handler: the callback's error as it was raised, its cause and context kept


class _KeepError(Exception):
    """The ``keep`` callback raised ``error``; none of the errors of damaged bytes."""

    def __init__(self, error: Exception) -> None:
        super().__init__()
        self.error = error


class _Reader:
    """One pass over the bytes of an MCAP file: the intact records, and what is damaged.

    The footer and summary section are read first (when the file has them), so that channels
    are known even where their record in the data section is damaged.
    """

    def __init__(self, path: Path, data: bytes, keep: Callable[[RecordedMessage], None] | None = None) -> None:
        self.data = data
        self.recording = Recording(path)
        self.collect = keep is None  # the messages go into the recording
        self.keep = self.recording.messages.append if keep is None else keep
        self.read_count = 0  # messages read so far
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, int, str | None]] = {}  # id -> (key, schema id, encoding)
        self.unnamed: list[tuple[int, int]] = []  # (message index, schema id) of messages read before their schema
        self.counts: dict[int, int] | None = None  # messages per channel id, from the statistics record

    def read(self) -> Recording:
        end = self._summary()
        pos = len(MAGIC)
        if pos < end and self.data[pos] != Opcode.HEADER:  # every writer's first record, flushed at once
            self._damaged(pos, f"the file starts with a {record_name(self.data[pos])} record, not a header")
        while pos < end:
            try:
                pos = self._record(pos, end)
            except UnreadableError as exc:
                resume = next_intact_chunk(self.data, pos + 1, end)
                if resume is None and exc.at_end and not self.recording.finished:
                    break  # the tail of a killed recorder's file
                self._damaged(pos, f"{exc}; " + (f"skipped {resume - pos} bytes to the next intact chunk"
                                                 if resume is not None else f"the {end - pos} bytes from here on "
                                                 "hold no readable chunk"))
                if resume is None:
                    break
                pos = resume
        if self.counts is not None:
            expected: collections.Counter[str] = collections.Counter()
            for channel, n in self.counts.items():
                expected[self.channels[channel][0] if channel in self.channels else f"<channel {channel}>"] += n
            self.recording.expected = dict(expected)
        for index, schema_id in self.unnamed:  # a schema record read after the channel's first messages
            if (name := self.schemas.get(schema_id)) is not None:
                self.recording.messages[index] = replace(self.recording.messages[index], schema=name)
        return self.recording

    def _damaged(self, offset: int, what: str) -> None:
        self.recording.damage.append(Damage(offset, what))

    def _summary(self) -> int:
        """Read the footer and the summary section; returns where the records to scan end."""
        data = self.data
        at = len(data) - len(MAGIC) - FOOTER.size
        if at < len(MAGIC) or not data.endswith(MAGIC):
            return len(data)
        opcode, length, start, _, crc = FOOTER.unpack_from(data, at)
        if opcode != Opcode.FOOTER or length != FOOTER.size - RECORD.size:
            return len(data)  # no footer: an unfinished file (or a damaged footer, which looks the same)
        self.recording.finished = True
        if start == 0:
            return at  # no summary section
        if not len(MAGIC) <= start < at or (crc and zlib.crc32(data[start:at + FOOTER.size - 4]) != crc):
            self._damaged(start if start < at else at, "the summary section fails its CRC check; its message "
                          "counts are not used")
            return at
        try:
            pos = start
            while pos < at:
                opcode, length = RECORD.unpack_from(data, pos)
                body = data[pos + RECORD.size:pos + RECORD.size + length]
                if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    self._definition(opcode, body)
                elif opcode == Opcode.STATISTICS:
                    self.counts = Statistics.read(ReadDataStream(io.BytesIO(body))).channel_message_counts
                pos += RECORD.size + length
        except PARSE_ERRORS as exc:  # a summary that passes its CRC check but was written so
            self._damaged(pos, f"unreadable summary section ({type(exc).__name__})")
        return start

    def _record(self, pos: int, end: int) -> int:
        """Read the top-level record at ``pos``; returns where the next one starts."""
        if end - pos < RECORD.size:
            raise UnreadableError("the data ends inside a record header", at_end=True)
        opcode, length = RECORD.unpack_from(self.data, pos)
        if opcode not in KNOWN:  # first: noise is no killed writer's last record, whatever length it reads as
            raise UnreadableError(f"unknown record type {record_name(opcode)}")
        if length > end - pos - RECORD.size:
            raise UnreadableError(f"{record_name(opcode)} record of {length} bytes runs past the end of the data",
                                   at_end=True)
        lo, hi = pos + RECORD.size, pos + RECORD.size + length
        if opcode == Opcode.CHUNK:
            self._chunk(pos, *chunk_records(self.data, lo, hi))
        elif opcode == Opcode.FOOTER:  # scanned only when the file does not end right after it
            self._damaged(pos, "the file does not end with this footer (damaged closing bytes, or bytes appended)")
            return end
        elif opcode in (Opcode.METADATA, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            try:
                if opcode == Opcode.METADATA:
                    metadata = Metadata.read(ReadDataStream(io.BytesIO(self.data[lo:hi])))
                    self.recording.metadata[metadata.name] = dict(metadata.metadata)
                elif opcode == Opcode.MESSAGE:
                    self._message(self.data[lo:hi])
                else:
                    self._definition(opcode, self.data[lo:hi])
            except PARSE_ERRORS as exc:
                raise UnreadableError(f"unreadable {record_name(opcode)} record ({type(exc).__name__})") from None
        return hi

    def _chunk(self, pos: int, records: bytes, crc: int, span: tuple[int, int]) -> None:
        """Read the records of the chunk at ``pos``; one that fails its CRC check is read as far as
        its records go, and its messages outside its time span are dropped."""
        damaged = crc != 0 and zlib.crc32(records) != crc
        read, dropped, offset, lost = self.read_count, collections.Counter(), 0, None
        while offset < len(records):
            try:
                opcode, length = RECORD.unpack_from(records, offset)
                if length > len(records) - offset - RECORD.size:
                    raise UnreadableError(f"{record_name(opcode)} record of {length} bytes runs past the end")
                body = records[offset + RECORD.size:offset + RECORD.size + length]
                if opcode == Opcode.MESSAGE:
                    if (why := self._message(body, span if damaged else None)) is not None:
                        dropped[why] += 1
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    self._definition(opcode, body)
                else:
                    raise UnreadableError(f"unknown record type {record_name(opcode)}")
            except (UnreadableError, *PARSE_ERRORS) as exc:
                why = str(exc) if isinstance(exc, UnreadableError) else f"unreadable record ({type(exc).__name__})"
                lost = f"its records from byte {offset} of {len(records)} on are lost ({why})"
                break
            offset += RECORD.size + length
        problems = [f"{n} messages dropped ({why})" for why, n in dropped.items()] + ([lost] if lost else [])
        if damaged or problems:
            self._damaged(pos, f"chunk{' fails its CRC check (damaged bytes inside)' if damaged else ''}; "
                          f"{self.read_count - read} messages read from it" +
                          "".join(f"; {p}" for p in problems))

    def _definition(self, opcode: int, body: bytes) -> None:
        """Note a schema's name or a channel's key; the first definition of an id holds (the
        summary's, when it is read first, is covered by a CRC)."""
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(stream)
            self.schemas.setdefault(schema.id, schema.name)
        else:
            channel = Channel.read(stream)
            self.channels.setdefault(channel.id, (channel.topic, channel.schema_id, channel.metadata.get("encoding")))

    def _message(self, body: bytes, span: tuple[int, int] | None = None) -> str | None:
        """Keep one message; returns why it is not kept: its channel is unknown, or (``span``
        given, a damaged chunk's) its log time lies outside its chunk's span."""
        if len(body) < MESSAGE.size:
            raise UnreadableError("message record shorter than a message header")
        channel_id, _, log_time, publish_time = MESSAGE.unpack_from(body)
        if channel_id not in self.channels:
            return "on a channel no readable channel record defines"
        if span is not None and not span[0] <= log_time <= span[1]:
            return "log time outside the chunk's time span"
        key, schema_id, encoding = self.channels[channel_id]
        schema = self.schemas.get(schema_id)
        if schema is None and schema_id and self.collect:
            self.unnamed.append((self.read_count, schema_id))
        try:
            self.keep(RecordedMessage(key, log_time, publish_time, body[MESSAGE.size:], schema, encoding,
                                      intact=span is None))
        except Exception as exc:
            raise _KeepError(exc) from None
        self.read_count += 1
        return None


