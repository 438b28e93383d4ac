"""Reading an MCAP recording of the bus: every intact message, and where the file is damaged.

A recorder that is killed leaves an unfinished file: the reader reads every complete record and
the file is just not ``finished``. A damaged file is read as far as its bytes allow: each chunk
is checked against its CRC, a broken record is skipped up to the next intact chunk, and each
damaged place becomes a :class:`Damage` saying what was lost. Damaged bytes never raise.
"""

from __future__ import annotations

import collections
import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata, Schema, Statistics
from mcap.stream_reader import get_chunk_data_stream

from shared.errors import EtdeepcError

MAGIC = b"\x89MCAP0\r\n"  # the first 8 bytes of every MCAP file


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema: str | None
    encoding: str | None


@dataclass(frozen=True)
class Damage:
    """A place in a file that could not be read as it was written.

    Attributes:
        offset: byte offset of the record in which the damage was found (the damaged bytes lie
            somewhere inside or just before it).
        what: what is wrong there and what was lost.
    """

    offset: int
    what: str

    def __str__(self) -> str:
        return f"byte ~{self.offset}: {self.what}"


@dataclass
class Recording:
    """Every readable message of a file, in file order, and what could not be read.

    Attributes:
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

    def keys(self) -> list[str]:
        """Keys in order of first appearance."""
        return list(dict.fromkeys(m.key for m in self.messages))

    def missing(self) -> dict[str, int] | None:
        """Messages per key that the file's statistics count but that were not read; None when unknown."""
        if self.expected is None:
            return None
        read = collections.Counter(m.key for m in self.messages)
        return {key: n - read[key] for key, n in sorted(self.expected.items()) if n > read[key]}


def read_recording(path: Path) -> Recording:
    """Read ``path``: every intact message, and a :class:`Damage` for each place that is not.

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
    return _Reader(path, data).read()


class _UnreadableError(Exception):
    """A record that cannot be read; ``at_end``: because the data ends inside it."""

    def __init__(self, why: str, at_end: bool = False) -> None:
        super().__init__(why)
        self.at_end = at_end


_RECORD = struct.Struct("<BQ")  # opcode, length of the body in bytes
_CHUNK = struct.Struct("<QQQII")  # message start and end time, uncompressed size, CRC, length of the compression name
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, summary offset start, summary CRC
_KNOWN = frozenset(Opcode)
_PARSE_ERRORS = (McapError, struct.error, ValueError, OverflowError, IndexError)  # what garbage makes mcap raise


def _name(opcode: int) -> str:
    return Opcode(opcode).name.lower() if opcode in _KNOWN else f"0x{opcode:02x}"


class _Reader:
    """One pass over the bytes of an MCAP file: the intact records, and what is damaged.

    The footer and summary section are read first (when the file has them), so that channels
    are known even where their record in the data section is damaged.
    """

    def __init__(self, path: Path, data: bytes) -> None:
        self.data = data
        self.recording = Recording(path)
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str | None, str | None]] = {}
        self.counts: dict[int, int] | None = None  # messages per channel id, from the statistics record

    def read(self) -> Recording:
        end = self._summary()
        pos = len(MAGIC)
        while pos < end:
            try:
                pos = self._record(pos, end)
            except _UnreadableError as exc:
                resume = self._next_chunk(pos + 1, end)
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
        return self.recording

    def _damaged(self, offset: int, what: str) -> None:
        self.recording.damage.append(Damage(offset, what))

    def _summary(self) -> int:
        """Read the footer and the summary section; returns where the records to scan end."""
        data = self.data
        at = len(data) - len(MAGIC) - _FOOTER.size
        if at < len(MAGIC) or not data.endswith(MAGIC):
            return len(data)
        opcode, length, start, _, crc = _FOOTER.unpack_from(data, at)
        if opcode != Opcode.FOOTER or length != _FOOTER.size - _RECORD.size:
            return len(data)  # no footer: an unfinished file (or a damaged footer, which looks the same)
        self.recording.finished = True
        if start == 0:
            return at  # no summary section
        if not len(MAGIC) <= start < at or (crc and zlib.crc32(data[start:at + _FOOTER.size - 4]) != crc):
            self._damaged(start if start < at else at, "the summary section fails its CRC check; its message "
                          "counts are not used")
            return at
        try:
            pos = start
            while pos < at:
                opcode, length = _RECORD.unpack_from(data, pos)
                body = data[pos + _RECORD.size:pos + _RECORD.size + length]
                if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    self._definition(opcode, body)
                elif opcode == Opcode.STATISTICS:
                    self.counts = Statistics.read(ReadDataStream(io.BytesIO(body))).channel_message_counts
                pos += _RECORD.size + length
        except _PARSE_ERRORS as exc:  # a summary that passes its CRC check but was written so
            self._damaged(pos, f"unreadable summary section ({type(exc).__name__})")
        return start

    def _record(self, pos: int, end: int) -> int:
        """Read the top-level record at ``pos``; returns where the next one starts."""
        if end - pos < _RECORD.size:
            raise _UnreadableError("the data ends inside a record header", at_end=True)
        opcode, length = _RECORD.unpack_from(self.data, pos)
        if length > end - pos - _RECORD.size:
            raise _UnreadableError(f"{_name(opcode)} record of {length} bytes runs past the end of the data",
                                   at_end=True)
        if opcode not in _KNOWN:
            raise _UnreadableError(f"unknown record type {_name(opcode)}")
        lo, hi = pos + _RECORD.size, pos + _RECORD.size + length
        if opcode == Opcode.CHUNK:
            self._chunk(pos, *self._chunk_records(lo, hi))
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
            except _PARSE_ERRORS as exc:
                raise _UnreadableError(f"unreadable {_name(opcode)} record ({type(exc).__name__})") from None
        return hi

    def _chunk_records(self, lo: int, hi: int) -> tuple[bytes, int, tuple[int, int]]:
        """The uncompressed records of the chunk whose body is ``data[lo:hi]``, their CRC (0: none)
        and the chunk's time span, ns. The header is checked before anything is copied."""
        if hi - lo < _CHUNK.size + 8:
            raise _UnreadableError("chunk record shorter than a chunk header")
        start, end, size, crc, name_length = _CHUNK.unpack_from(self.data, lo)
        at = lo + _CHUNK.size + name_length
        if at + 8 > hi or at + 8 + struct.unpack_from("<Q", self.data, at)[0] != hi:
            raise _UnreadableError("chunk header does not match its record's length")
        compression = self.data[lo + _CHUNK.size:at].decode("utf-8", "replace")
        if not compression:
            return self.data[at + 8:hi], crc, (start, end)
        chunk = Chunk(compression=compression, data=self.data[at + 8:hi], message_start_time=start,
                      message_end_time=end, uncompressed_crc=crc, uncompressed_size=size)
        try:
            stream, length = get_chunk_data_stream(chunk)
            return stream.read(length), crc, (start, end)
        except Exception as exc:  # noqa: BLE001 - whatever a decompressor makes of damaged bytes
            raise _UnreadableError(f"chunk data does not decompress ({type(exc).__name__}: {exc})") from None

    def _chunk(self, pos: int, records: bytes, crc: int, span: tuple[int, int]) -> None:
        """Read the records of the chunk at ``pos``; one that fails its CRC check is read as far as
        its records go, and its messages outside its time span are dropped."""
        damaged = crc != 0 and zlib.crc32(records) != crc
        read, dropped, offset, lost = len(self.recording.messages), collections.Counter(), 0, None
        while offset < len(records):
            try:
                opcode, length = _RECORD.unpack_from(records, offset)
                if length > len(records) - offset - _RECORD.size:
                    raise _UnreadableError(f"{_name(opcode)} record of {length} bytes runs past the end")
                body = records[offset + _RECORD.size:offset + _RECORD.size + length]
                if opcode == Opcode.MESSAGE:
                    if (why := self._message(body, span if damaged else None)) is not None:
                        dropped[why] += 1
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    self._definition(opcode, body)
                else:
                    raise _UnreadableError(f"unknown record type {_name(opcode)}")
            except (_UnreadableError, *_PARSE_ERRORS) as exc:
                why = str(exc) if isinstance(exc, _UnreadableError) else f"unreadable record ({type(exc).__name__})"
                lost = f"its records from byte {offset} of {len(records)} on are lost ({why})"
                break
            offset += _RECORD.size + length
        problems = [f"{n} messages dropped ({why})" for why, n in dropped.items()] + ([lost] if lost else [])
        if damaged or problems:
            self._damaged(pos, f"chunk{' fails its CRC check (damaged bytes inside)' if damaged else ''}; "
                          f"{len(self.recording.messages) - read} messages read from it" +
                          "".join(f"; {p}" for p in problems))

    def _next_chunk(self, start: int, end: int) -> int | None:
        """Offset of the first chunk record at or after ``start`` that passes its CRC check (one
        without a CRC cannot be told from noise, so it is no place to resume)."""
        at = self.data.find(bytes([Opcode.CHUNK]), start, end)
        while at != -1:
            if end - at >= _RECORD.size:
                hi = at + _RECORD.size + struct.unpack_from("<Q", self.data, at + 1)[0]
                if hi <= end:
                    try:
                        records, crc, _ = self._chunk_records(at + _RECORD.size, hi)
                        if crc != 0 and zlib.crc32(records) == crc:
                            return at
                    except _UnreadableError:
                        pass
            at = self.data.find(bytes([Opcode.CHUNK]), at + 1, end)
        return None

    def _definition(self, opcode: int, body: bytes) -> None:
        """Note a schema's name or a channel's key; the first definition of an id holds (the
        summary's, when it is read first, is covered by a CRC)."""
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(stream)
            self.schemas.setdefault(schema.id, schema.name)
        else:
            channel = Channel.read(stream)
            self.channels.setdefault(channel.id, (channel.topic, self.schemas.get(channel.schema_id),
                                                  channel.metadata.get("encoding")))

    def _message(self, body: bytes, span: tuple[int, int] | None = None) -> str | None:
        """Keep one message; returns why it is not kept: its channel is unknown, or (``span``
        given, a damaged chunk's) its log time lies outside its chunk's span."""
        if len(body) < _MESSAGE.size:
            raise _UnreadableError("message record shorter than a message header")
        channel_id, _, log_time, publish_time = _MESSAGE.unpack_from(body)
        if channel_id not in self.channels:
            return "on a channel no readable channel record defines"
        if span is not None and not span[0] <= log_time <= span[1]:
            return "log time outside the chunk's time span"
        key, schema, encoding = self.channels[channel_id]
        self.recording.messages.append(RecordedMessage(key, log_time, publish_time, body[_MESSAGE.size:], schema,
                                                       encoding))
        return None


