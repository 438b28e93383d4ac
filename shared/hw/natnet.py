"""NatNet (OptiTrack Motive) packets: parse frames of data. No sockets (requests and server info:
:mod:`shared.hw.natnet_requests`).

Every packet starts with a message id (uint16) and its payload size in bytes (uint16), little endian.
A frame of data (``NAT_FRAMEOFDATA``) is, in order: frame number; marker sets (name, markers);
legacy unlabeled markers; rigid bodies (id, position x y z in m, quaternion qx qy qz qw, mean
marker error in m, params whose bit 0 is "tracking valid"); skeletons; assets (4.1 on);
labeled markers; force plates; devices; then the suffix (timecode, timecode subframe, timestamp
in s, high-resolution stamps, the precision timestamp, params, end tag). NatNet 3.0, 3.1 and
4.0 lay the frame out alike; 4.1 puts a byte count after each section's item count and adds the
asset section. The precision timestamp is 4.1's for the C++ sample client and 4.0's already for
the Python one: a 4.0 frame is read with or without it (see :func:`parse_frame`).

A packet that is truncated or does not add up raises :class:`NatNetError` naming what was being
read and the byte offset, never an IndexError or struct.error.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from shared.errors import EtdeepcError, InputError

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

MULTICAST_GROUP = "239.255.42.99"
COMMAND_PORT = 1510
DATA_PORT = 1511
SUPPORTED_VERSIONS: tuple[tuple[int, int], ...] = ((3, 0), (3, 1), (4, 0), (4, 1))
SUPPORTED = ", ".join(f"{major}.{minor}" for major, minor in SUPPORTED_VERSIONS)  # in words
NAME_BYTES = 256  # the fixed-size application name of NAT_CONNECT and NAT_SERVERINFO

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_RIGID_BODY = struct.Struct("<i3f4ffh")  # id, x y z, qx qy qz qw, mean error, params
_LABELED_MARKER_BYTES = 26  # id, x y z, size, params (int16), residual
_TIMING = struct.Struct("<IId")  # timecode, timecode subframe, timestamp
_STAMPS = 3 * 8  # camera mid-exposure, data received, transmit stamps
_PRECISION = 2 * 4  # the precision timestamp: seconds, fraction
_TAIL = 2 + 4  # frame params, end-of-data tag


class NatNetError(EtdeepcError):
    """A NatNet packet that is truncated or malformed.

    Attributes:
        reason: what was wrong.
        offset: byte offset in the packet (header included) where it was found.
    """

    def __init__(self, reason: str, offset: int) -> None:
        super().__init__(f"{reason} (at byte {offset})")
        self.reason = reason
        self.offset = offset


@dataclass(frozen=True, eq=False)
class RigidBody:
    """One rigid body of a frame: streaming id, (3,) position x y z in Motive's frame (m), (4,)
    quaternion qx qy qz qw, whether Motive tracked it in this frame, mean marker error (m)."""

    id: int
    position_m: np.ndarray
    quaternion: np.ndarray
    tracking_valid: bool
    mean_error_m: float


@dataclass(frozen=True)
class Frame:
    """What a frame of data carries for us: its number, rigid bodies by id, the timestamp (s) if sent."""

    number: int
    rigid_bodies: dict[int, RigidBody] = field(default_factory=dict)
    timestamp_s: float | None = None


def parse_version(text: str, field: str = "natnet_version") -> tuple[int, int]:
    """``"4.1"`` -> (4, 1); raises :class:`InputError` naming ``field`` unless it is a supported version."""
    try:
        major, minor = (int(part) for part in text.strip().split("."))
    except ValueError:
        raise InputError(field, f"{text!r} is not a version like 4.1") from None
    if (major, minor) not in SUPPORTED_VERSIONS:
        raise InputError(field, f"NatNet {major}.{minor} is not supported; one of {SUPPORTED}")
    return major, minor


class Cursor:
    """Reads little-endian fields from ``data[pos:end]``, raising NatNetError past ``end``."""

    def __init__(self, data: bytes | memoryview, pos: int, end: int) -> None:
        self.data, self.pos, self.end = data, pos, end

    def left(self) -> int:
        return self.end - self.pos

    def need(self, size: int, what: str) -> None:
        if size > self.left():
            raise NatNetError(f"{what}: needs {size} bytes, {self.left()} left", self.pos)

    def unpack(self, fmt: struct.Struct, what: str) -> tuple:
        self.need(fmt.size, what)
        values = fmt.unpack_from(self.data, self.pos)
        self.pos += fmt.size
        return values

    def skip(self, size: int, what: str) -> None:
        self.need(size, what)
        self.pos += size

    def count(self, what: str, item_bytes: int) -> int:
        """An item count, checked against the bytes left (each item takes at least ``item_bytes``)."""
        at = self.pos
        (n,) = self.unpack(_I32, f"{what} count")
        if n < 0 or n * item_bytes > self.left():
            raise NatNetError(f"{what} count {n} does not fit the {self.left()} bytes left", at)
        return n

    def cstring(self, what: str) -> None:
        end = bytes(self.data[self.pos:self.end]).find(b"\0")
        if end < 0:
            raise NatNetError(f"{what}: no terminating zero before the end", self.pos)
        self.pos += end + 1


def message_id(packet: bytes) -> int:
    """The message id of a packet (raises NatNetError when it is shorter than its header)."""
    return read_payload(packet)[0]


def read_payload(packet: bytes, expect: int | None = None) -> tuple[int, Cursor]:
    """(message id, cursor over the payload its header declares)."""
    if len(packet) < _HEADER.size:
        raise NatNetError(f"a packet of {len(packet)} bytes is shorter than the 4-byte header", 0)
    ident, size = _HEADER.unpack_from(packet, 0)
    if expect is not None and ident != expect:
        raise NatNetError(f"message id {ident} where {expect} was expected", 0)
    if len(packet) - _HEADER.size < size:
        raise NatNetError(f"header declares {size} payload bytes, the packet carries {len(packet) - _HEADER.size}", 2)
    return ident, Cursor(packet, _HEADER.size, _HEADER.size + size)


def _section(cur: Cursor, sized: bool, what: str, item_bytes: int) -> tuple[int, Cursor]:
    """A section's item count and a cursor bounded by its byte count (4.1 on) or by the packet."""
    n = cur.count(what, item_bytes)
    if not sized:
        return n, cur
    at = cur.pos
    (size,) = cur.unpack(_I32, f"{what} byte count")
    if size < 0 or size > cur.left():
        raise NatNetError(f"{what} byte count {size} does not fit the {cur.left()} bytes left", at)
    if n * item_bytes > size:
        raise NatNetError(f"{n} {what} cannot fit in the {size} bytes the section declares", at)
    return n, Cursor(cur.data, cur.pos, cur.pos + size)


def _close(cur: Cursor, inner: Cursor, what: str) -> None:
    """End a section: a sized one must have been read exactly."""
    if inner is cur:
        return
    if inner.left():
        raise NatNetError(f"{what}: {inner.left()} bytes of the declared byte count were not used", inner.pos)
    cur.pos = inner.end


def _rigid_body(cur: Cursor, what: str) -> RigidBody:
    ident, x, y, z, qx, qy, qz, qw, error, params = cur.unpack(_RIGID_BODY, what)
    return RigidBody(ident, np.array([x, y, z]), np.array([qx, qy, qz, qw]), bool(params & 0x01), float(error))


def _channels(cur: Cursor, what: str) -> None:
    """Skip one force plate or device: id, channel count, per channel a frame count and its floats."""
    cur.skip(4, f"{what} id")
    for _ in range(cur.count(f"{what} channel", 4)):
        cur.skip(4 * cur.count(f"{what} channel frame", 4), f"{what} channel frames")


def parse_frame(packet: bytes, version: tuple[int, int]) -> Frame:
    """Parse a NAT_FRAMEOFDATA packet (header included) of NatNet ``version`` (major, minor).

    Returns:
        the frame: its number, rigid bodies by id, and the timestamp in s when the suffix carries one.

    Raises:
        NatNetError: not a frame, truncated, or a count or byte count that does not add up.
    """
    if version not in SUPPORTED_VERSIONS:
        raise InputError("version", f"NatNet {version} is not supported; one of {SUPPORTED}")
    sized = version >= (4, 1)
    _, cur = read_payload(packet, NAT_FRAMEOFDATA)
    at = cur.pos
    (number,) = cur.unpack(_I32, "frame number")
    if number < 0:
        raise NatNetError(f"frame number {number} is negative", at)
    n, sets = _section(cur, sized, "marker sets", 5)
    for _ in range(n):
        sets.cstring("marker set name")
        sets.skip(12 * sets.count("marker set markers", 12), "marker set markers")
    _close(cur, sets, "marker sets")
    n, legacy = _section(cur, sized, "unlabeled markers", 12)
    legacy.skip(12 * n, "unlabeled markers")
    _close(cur, legacy, "unlabeled markers")
    n, section = _section(cur, sized, "rigid bodies", _RIGID_BODY.size)
    bodies = {}
    for _ in range(n):
        body = _rigid_body(section, "rigid body")
        bodies[body.id] = body
    _close(cur, section, "rigid bodies")
    _skip_after_bodies(cur, sized)
    timestamp = None
    if cur.left():  # the suffix; a frame cut right after its sections carries no timestamp
        timestamp = float(cur.unpack(_TIMING, "frame suffix (timecode, timestamp)")[2])
        cur.skip(_STAMPS, "frame suffix (high-resolution stamps)")
        # The precision timestamp: the SDK's C++ PacketClient reads it from NatNet 4.1 on, its Python
        # sample from 4.0 on (with a comment saying 4.1). So a 4.0 frame may or may not carry those
        # 8 bytes: they are there when the suffix is long enough to hold them before params and tag.
        if sized or (version == (4, 0) and cur.left() >= _PRECISION + _TAIL):
            cur.skip(_PRECISION, "frame suffix (precision timestamp)")
        cur.skip(2, "frame suffix (params)")
    return Frame(number, bodies, timestamp)  # the end-of-data tag after the params is not needed


def _skip_after_bodies(cur: Cursor, sized: bool) -> None:
    """Skip, validating, the sections between the rigid bodies and the suffix."""
    n, skeletons = _section(cur, sized, "skeletons", 8)
    for _ in range(n):
        skeletons.skip(4, "skeleton id")
        skeletons.skip(_RIGID_BODY.size * skeletons.count("skeleton rigid bodies", _RIGID_BODY.size),
                       "skeleton rigid bodies")
    _close(cur, skeletons, "skeletons")
    if sized:
        n, assets = _section(cur, sized, "assets", 12)
        assets.pos = assets.end  # the byte count says where they end: not needed here
        _close(cur, assets, "assets")
    n, labeled = _section(cur, sized, "labeled markers", _LABELED_MARKER_BYTES)
    labeled.skip(_LABELED_MARKER_BYTES * n, "labeled markers")
    _close(cur, labeled, "labeled markers")
    for what in ("force plate", "device"):
        n, section = _section(cur, sized, f"{what}s", 8)
        for _ in range(n):
            _channels(section, what)
        _close(cur, section, f"{what}s")
