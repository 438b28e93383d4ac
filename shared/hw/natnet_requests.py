"""NatNet requests and their replies: NAT_CONNECT and the server info, the bitstream query, keep-alives. No sockets.

A server states two NatNet versions. NAT_SERVERINFO, its answer to NAT_CONNECT, names its native
version; what it actually streams is Motive's "bitstream" setting, which may be set lower. A
client learns that one with a NAT_REQUEST whose payload is the zero-terminated string
``Bitstream``; the server answers with a NAT_RESPONSE string such as ``Bitstream,4.1`` (the
NatNet SDK's Python sample reads the version as the part after the comma, split at the dots).
A server too old to know the query answers NAT_UNRECOGNIZED_REQUEST, or nothing.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from shared.hw.natnet import (
    NAME_BYTES,
    NAT_CONNECT,
    NAT_KEEPALIVE,
    NAT_REQUEST,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NatNetError,
    read_payload,
)

BITSTREAM_QUERY = "Bitstream"
CONNECT_BYTES = 271  # the NAT_CONNECT payload the SDK's Python sample sends (see connect_request)

_HEADER = struct.Struct("<HH")
_SENDER = struct.Struct(f"<{NAME_BYTES}s4B4B")  # name, application version, NatNet version
_CONNECTION_INFO = struct.Struct("<QHB4B")  # clock frequency, data port, multicast flag, group
_CONNECT_OPTIONS = struct.Struct("<B4B")  # subscribed data only, bitstream version


@dataclass(frozen=True)
class ServerInfo:
    """A NAT_SERVERINFO reply: the streaming application and its native NatNet version (major, minor,
    build, revision); the connection fields (NatNet 3.0 on) are None when the reply is the short, older one."""

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None

    @property
    def version(self) -> tuple[int, int]:
        """(major, minor) of the server's native NatNet version (it may stream a lower one: its bitstream)."""
        return self.natnet_version[0], self.natnet_version[1]


def parse_server_info(packet: bytes) -> ServerInfo:
    """Parse a NAT_SERVERINFO packet: name (256 bytes), application version, NatNet version (4 bytes
    each), then (NatNet 3.0 on) clock frequency, data port, multicast flag and group.

    Raises:
        NatNetError: not a server info, or shorter than its fixed part.
    """
    _, cur = read_payload(packet, NAT_SERVERINFO)
    name, *versions = cur.unpack(_SENDER, "server info (name and versions)")
    info = ServerInfo(name.split(b"\0", 1)[0].decode("utf-8", "replace"), tuple(versions[:4]), tuple(versions[4:]))
    if cur.left() < _CONNECTION_INFO.size:
        return info
    _, port, multicast, *group = cur.unpack(_CONNECTION_INFO, "server connection info")
    return ServerInfo(info.app_name, info.app_version, info.natnet_version, port, bool(multicast),
                      ".".join(str(part) for part in group))


def connect_request(app_name: str = "etdeepc") -> bytes:
    """A NAT_CONNECT request of the layout the NatNet SDK's Python sample sends (271 payload bytes).

    Bytes 0-263 are the C++ ``sSender`` (name, then application and NatNet versions, left zero as
    both SDK samples leave them), 264-268 its ``sConnectionOptions`` (subscribed data only: no;
    bitstream version 0.0.0.0, which leaves the server streaming its own bitstream, learnt with
    :func:`bitstream_request`), then zeros: the Python sample's 270-byte array and its closing zero.
    The C++ PacketClient puts the same options at the same offsets and pads with 4 bytes instead
    (``sizeof(sSender) + sizeof(sConnectionOptions) + 4``), so the server reads the options at
    their offsets; 271 is the length of the two that is sent by the sample written for current Motive.
    """
    sender = _SENDER.pack(app_name.encode()[:NAME_BYTES - 1], 0, 0, 0, 0, 0, 0, 0, 0)
    options = _CONNECT_OPTIONS.pack(0, 0, 0, 0, 0)
    payload = (sender + options).ljust(CONNECT_BYTES, b"\0")
    return _HEADER.pack(NAT_CONNECT, len(payload)) + payload


def bitstream_request() -> bytes:
    """The NAT_REQUEST that asks for the version the server streams (its reply: :func:`parse_bitstream_reply`)."""
    payload = BITSTREAM_QUERY.encode() + b"\0"
    return _HEADER.pack(NAT_REQUEST, len(payload)) + payload


def request_text(packet: bytes) -> str:
    """The zero-terminated string a NAT_REQUEST or NAT_RESPONSE carries (raises NatNetError if it has none)."""
    _, cur = read_payload(packet)
    text = bytes(cur.data[cur.pos:cur.end])
    if b"\0" not in text:
        raise NatNetError("request or response string: no terminating zero before the end", cur.pos)
    return text.split(b"\0", 1)[0].decode("utf-8", "replace")


def parse_bitstream_reply(packet: bytes) -> tuple[int, int] | None:
    """(major, minor) from a NAT_RESPONSE ``Bitstream,4.1`` (build and revision may follow);
    None for any other response (a 4-byte result code, another command's string).

    Raises:
        NatNetError: not a NAT_RESPONSE, or a ``Bitstream`` reply whose version does not read.
    """
    _, cur = read_payload(packet, NAT_RESPONSE)
    if cur.left() == 4:  # a command's integer result, not a string
        return None
    text = request_text(packet)
    name, _, version = text.partition(",")
    if name != BITSTREAM_QUERY:
        return None
    try:
        major, minor = (int(part) for part in version.split(".")[:2])
    except ValueError:
        raise NatNetError(f"bitstream reply {text!r} names no version like 4.1", cur.pos) from None
    return major, minor


def keep_alive_request() -> bytes:
    """A NAT_KEEPALIVE request (a unicast client sends it so the server keeps streaming to it)."""
    return _HEADER.pack(NAT_KEEPALIVE, 0)
