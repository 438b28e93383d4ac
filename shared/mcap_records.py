"""The byte layout of MCAP records (the MCAP specification), the checks the damage-tolerant
reader (:mod:`shared.recording_read`) makes of a chunk (its header against its record's length,
its data against its CRC) and the :class:`Damage` it reports."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Chunk
from mcap.stream_reader import get_chunk_data_stream

MAGIC = b"\x89MCAP0\r\n"  # the first 8 bytes of every MCAP file


class UnreadableError(Exception):
    """A record that cannot be read; ``at_end``: because the data ends inside it."""

    def __init__(self, why: str, at_end: bool = False) -> None:
        super().__init__(why)
        self.at_end = at_end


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


RECORD = struct.Struct("<BQ")  # opcode, length of the body in bytes
CHUNK = struct.Struct("<QQQII")  # message start and end time, uncompressed size, CRC, length of the compression name
MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, summary offset start, summary CRC
KNOWN = frozenset(Opcode)
PARSE_ERRORS = (McapError, struct.error, ValueError, OverflowError, IndexError)  # what garbage makes mcap raise


def record_name(opcode: int) -> str:
    """An opcode as the specification names it (``chunk``), or in hex when it names none."""
    return Opcode(opcode).name.lower() if opcode in KNOWN else f"0x{opcode:02x}"


def chunk_records(data: bytes, lo: int, hi: int) -> tuple[bytes, int, tuple[int, int]]:
    """The uncompressed records of the chunk whose body is ``data[lo:hi]``, their CRC (0: none)
    and the chunk's time span, ns. The header is checked before anything is copied."""
    if hi - lo < CHUNK.size + 8:
        raise UnreadableError("chunk record shorter than a chunk header")
    start, end, size, crc, name_length = CHUNK.unpack_from(data, lo)
    at = lo + CHUNK.size + name_length
    if at + 8 > hi or at + 8 + struct.unpack_from("<Q", data, at)[0] != hi:
        raise UnreadableError("chunk header does not match its record's length")
    compression = data[lo + CHUNK.size:at].decode("utf-8", "replace")
    if not compression:
        return data[at + 8:hi], crc, (start, end)
    chunk = Chunk(compression=compression, data=data[at + 8:hi], message_start_time=start,
                  message_end_time=end, uncompressed_crc=crc, uncompressed_size=size)
    try:
        stream, length = get_chunk_data_stream(chunk)
        return stream.read(length), crc, (start, end)
    except Exception as exc:  # whatever a decompressor makes of damaged bytes
        raise UnreadableError(f"chunk data does not decompress ({type(exc).__name__}: {exc})") from None


def next_intact_chunk(data: bytes, start: int, end: int) -> int | None:
    """Offset of the first chunk record at or after ``start`` that passes its CRC check (one
    without a CRC cannot be told from noise, so it is no place to resume)."""
    at = data.find(bytes([Opcode.CHUNK]), start, end)
    while at != -1:
        if end - at >= RECORD.size:
            hi = at + RECORD.size + struct.unpack_from("<Q", data, at + 1)[0]
            if hi <= end:
                try:
                    records, crc, _ = chunk_records(data, at + RECORD.size, hi)
                    if crc != 0 and zlib.crc32(records) == crc:
                        return at
                except UnreadableError:
                    pass
        at = data.find(bytes([Opcode.CHUNK]), at + 1, end)
    return None
