"""An OptiTrack (Motive) stand-in that streams NatNet frames of one rigid body: the mocap's twin.

:class:`NatNetTwin` answers NAT_CONNECT on its command port with a NAT_SERVERINFO of its native
NatNet version, the ``Bitstream`` query with the version it streams (its bitstream, which may be
lower, as Motive's setting may be; or, like an older server, not at all) and streams frames of
its bitstream version at ``rate_hz``, by multicast (group, data port, outgoing interface) or
by unicast to each client that connected (and keeps sending keep-alives or other requests). The
frames carry one rigid body at the tip that ``tip_source`` reports (mm, arm frame; streamed in m),
with optional seeded noise, plus a marker set, an unlabeled and a labeled marker, so a reader must
skip what it does not use. ``set_body`` marks the body untracked or leaves it out.

The encoder below is written from the packet layout (see :mod:`shared.hw.natnet` and
:mod:`shared.hw.natnet_requests`), section by section, independently of the parser.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from shared.errors import EtdeepcError, InputError
from shared.hw import natnet
from shared.hw.udp_thread import UdpThread

log = logging.getLogger(__name__)

BodyState = Literal["tracked", "untracked", "missing"]
BitstreamReply = Literal["answer", "unrecognized", "silent"]
_MARKER_OFFSETS_M = ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (-0.01, -0.01, 0.0))  # the body's three markers


def _section(count: int, body: bytes, sized: bool) -> bytes:
    """A frame section: item count, then (4.1 on) its byte count, then the items."""
    return struct.pack("<i", count) + (struct.pack("<i", len(body)) if sized else b"") + body


def encode_frame(number: int, version: tuple[int, int], body_id: int, position_m: Sequence[float],
                 state: BodyState, timestamp_s: float) -> bytes:
    """A whole NAT_FRAMEOFDATA packet of ``version`` with one rigid body (identity orientation) and a
    little of everything else. Args: position_m (3,) m; timestamp_s the frame's time, s."""
    sized = version >= (4, 1)
    x, y, z = (float(v) for v in position_m)
    markers = [(x + dx, y + dy, z + dz) for dx, dy, dz in _MARKER_OFFSETS_M]
    marker_sets = b"tip\0" + struct.pack("<i", len(markers)) + b"".join(struct.pack("<3f", *m) for m in markers)
    unlabeled = struct.pack("<3f", x, y + 0.2, z)  # a stray reflection beside the arm
    bodies = [] if state == "missing" else [
        struct.pack("<i3f4ffh", body_id, x, y, z, 0.0, 0.0, 0.0, 1.0, 2e-4, 1 if state == "tracked" else 0)]
    labeled = struct.pack("<i3ffhf", (body_id << 16) | 1, *markers[0], 0.014, 0x08, 1e-4)
    data = struct.pack("<i", number)
    data += _section(1, marker_sets, sized)
    data += _section(1, unlabeled, sized)
    data += _section(len(bodies), b"".join(bodies), sized)
    data += _section(0, b"", sized)  # skeletons
    if sized:
        data += _section(0, b"", sized)  # assets
    data += _section(1, labeled, sized)
    data += _section(0, b"", sized) + _section(0, b"", sized)  # force plates, devices
    ticks = int(timestamp_s * 1e7)  # high-resolution clock at 10 MHz
    data += struct.pack("<IId", 0, 0, timestamp_s) + struct.pack("<3Q", ticks, ticks, ticks)
    if sized:
        data += struct.pack("<II", int(timestamp_s), int((timestamp_s % 1.0) * 2**32))
    data += struct.pack("<hi", 0, 0)  # frame params, end-of-data tag
    return struct.pack("<HH", natnet.NAT_FRAMEOFDATA, len(data)) + data


def encode_server_info(version: tuple[int, int], data_port: int, multicast: bool, group: str,
                       app_name: str = "NatNetTwin") -> bytes:
    """A NAT_SERVERINFO packet announcing NatNet ``version`` and the stream's connection."""
    payload = struct.pack("<256s4B4B", app_name.encode()[:255], 3, 1, 0, 0, *version, 0, 0)
    payload += struct.pack("<QHB4B", 10_000_000, data_port, int(multicast), *socket.inet_aton(group))
    return struct.pack("<HH", natnet.NAT_SERVERINFO, len(payload)) + payload


def encode_bitstream_reply(version: tuple[int, int]) -> bytes:
    """The NAT_RESPONSE to the ``Bitstream`` query: ``Bitstream,<major>.<minor>`` and its zero."""
    payload = f"Bitstream,{version[0]}.{version[1]}".encode() + b"\0"
    return struct.pack("<HH", natnet.NAT_RESPONSE, len(payload)) + payload


class NatNetTwin(UdpThread):
    """A NatNet server stand-in on ``address``: a context manager serving in a thread.

    Args:
        tip_source: returns the tip (3,) in mm, arm frame; called once per frame.
        version: its native NatNet version, e.g. "4.1": what its NAT_SERVERINFO names.
        bitstream: the version it streams and names in its reply to the ``Bitstream`` query, at
            most ``version``; None: ``version``.
        bitstream_reply: "answer" the query, or behave like a server that does not know it:
            "unrecognized" (NAT_UNRECOGNIZED_REQUEST) or "silent" (no reply).
        bitstream_delay_s: how long it takes to answer the query (a busy server), s.
        rate_hz: frame rate, Hz.
        rigid_body_id: streaming id of the tip's body.
        transport: "multicast" to ``group``:``data_port`` out of ``interface``, or "unicast" to
            every client that sent NAT_CONNECT (dropped after ``client_timeout_s`` s of silence).
        address: where the command port listens; ``command_port`` 0 picks a free one.
        noise_mm: standard deviation of the position noise, mm; ``seed`` seeds it.
    """

    def __init__(self, tip_source: Callable[[], Sequence[float]], *, version: str = "4.1",
                 bitstream: str | None = None, bitstream_reply: BitstreamReply = "answer", rate_hz: float = 120.0,
                 rigid_body_id: int = 1, transport: Literal["multicast", "unicast"] = "unicast",
                 address: str = "127.0.0.1", command_port: int = 0, group: str = natnet.MULTICAST_GROUP,
                 data_port: int = natnet.DATA_PORT, interface: str = "127.0.0.1", noise_mm: float = 0.0,
                 seed: int = 0, client_timeout_s: float = 10.0, bitstream_delay_s: float = 0.0) -> None:
        super().__init__("natnet twin")
        if not rate_hz > 0:
            raise InputError("rate_hz", f"{rate_hz} is not a positive rate")
        if noise_mm < 0:
            raise InputError("noise_mm", f"{noise_mm} is negative")
        if bitstream_delay_s < 0:
            raise InputError("bitstream_delay_s", f"{bitstream_delay_s} is negative")
        if bitstream_reply not in ("answer", "unrecognized", "silent"):
            raise InputError("bitstream_reply", f"{bitstream_reply!r} is not answer, unrecognized or silent")
        self.tip_source, self.version = tip_source, natnet.parse_version(version, "version")
        self.bitstream = self.version if bitstream is None else natnet.parse_version(bitstream, "bitstream")
        if self.bitstream > self.version:
            raise InputError("bitstream", f"NatNet {bitstream} is above the native version {version}")
        self.bitstream_reply, self.bitstream_delay_s = bitstream_reply, bitstream_delay_s
        self._replies: list[tuple[float, bytes, tuple[str, int]]] = []  # (due, packet, to): delayed answers
        self.period_s, self.rigid_body_id, self.transport = 1.0 / rate_hz, rigid_body_id, transport
        self.address, self.group, self.data_port, self.interface = address, group, data_port, interface
        self.noise_mm, self.client_timeout_s = noise_mm, client_timeout_s
        self._requested_port = command_port
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._sent = threading.Condition(self._lock)
        self._state: BodyState = "tracked"
        self._clients: dict[tuple[str, int], float] = {}
        self.frames_sent = 0
        self._start = 0.0

    @property
    def command_port(self) -> int:
        """The command port it listens on (known once entered)."""
        if self._command is None:
            raise EtdeepcError("the NatNet twin is not serving: use it as a context manager")
        return self._command.getsockname()[1]

    def clients(self) -> list[tuple[str, int]]:
        """The unicast clients it streams to now."""
        with self._lock:
            return list(self._clients)

    def set_body(self, state: BodyState) -> int:
        """Mark the rigid body tracked, untracked or missing from the next frame on; returns the number
        of the last frame sent before the change (0 if none)."""
        if state not in ("tracked", "untracked", "missing"):
            raise InputError("state", f"{state!r} is not tracked, untracked or missing")
        with self._lock:
            self._state = state
            return self.frames_sent

    def wait_sent(self, number: int, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` s until frame ``number`` has been sent; whether it was."""
        with self._sent:
            return self._sent.wait_for(lambda: self.frames_sent >= number, timeout_s)

    def packet(self, number: int, timestamp_s: float) -> bytes:
        """Frame ``number`` at ``timestamp_s`` s: the tip from ``tip_source`` in m, plus noise."""
        tip_mm = np.asarray(self.tip_source(), dtype=float).reshape(3)
        if self.noise_mm:
            tip_mm = tip_mm + self._rng.normal(0.0, self.noise_mm, 3)
        return encode_frame(number, self.bitstream, self.rigid_body_id, tip_mm / 1000.0, self._state, timestamp_s)

    def _open(self) -> None:
        """Bind the command port and, for multicast, open the data socket; the stream's clock starts."""
        self._command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._command.bind((self.address, self._requested_port))
        if self.transport == "multicast":
            self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.interface))
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self._start = time.monotonic()

    def _serve(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._command], [], [], max(0.0, min(next_at - time.monotonic(), 0.1)))
            if ready:
                self._answer(*self._command.recvfrom(65536))
            now = time.monotonic()
            while self._replies and self._replies[0][0] <= now:
                _, reply, to = self._replies.pop(0)
                self._command.sendto(reply, to)
            if now >= next_at:
                self._send_frame(now)
                next_at = max(next_at + self.period_s, now - self.period_s)  # late: catch up at most one frame

    def _answer(self, packet: bytes, sender: tuple[str, int]) -> None:
        try:
            ident = natnet.message_id(packet)
        except natnet.NatNetError:
            log.warning("twin: a %d-byte packet from %s:%d is no NatNet request", len(packet), *sender)
            return
        if ident == natnet.NAT_CONNECT:
            self._command.sendto(encode_server_info(self.version, self.data_port, self.transport == "multicast",
                                                    self.group), sender)
        elif ident == natnet.NAT_REQUEST and self._is_bitstream_query(packet):
            if self.bitstream_reply == "answer":
                self._replies.append((time.monotonic() + self.bitstream_delay_s, encode_bitstream_reply(self.bitstream),
                                      sender))
            elif self.bitstream_reply == "unrecognized":
                self._command.sendto(struct.pack("<HH", natnet.NAT_UNRECOGNIZED_REQUEST, 0), sender)
            return  # a query: only NAT_CONNECT and keep-alives make a client
        elif ident != natnet.NAT_KEEPALIVE:
            self._command.sendto(struct.pack("<HH", natnet.NAT_UNRECOGNIZED_REQUEST, 0), sender)
            return
        with self._lock:
            self._clients[sender] = time.monotonic()

    @staticmethod
    def _is_bitstream_query(packet: bytes) -> bool:
        """Whether a NAT_REQUEST asks ``Bitstream`` (its payload, up to the zero, is that word)."""
        size = struct.unpack_from("<H", packet, 2)[0]
        return packet[4:4 + size].split(b"\0", 1)[0] == b"Bitstream"

    def _send_frame(self, now: float) -> None:
        with self._lock:
            number = self.frames_sent + 1
            try:
                packet = self.packet(number, now - self._start)
            except Exception:  # a broken tip source must not end the stream silently: say so, then skip
                log.exception("twin: the tip source failed")
                return
            self.frames_sent = number
            self._sent.notify_all()
            self._clients = {c: t for c, t in self._clients.items() if now - t <= self.client_timeout_s}
            targets = [(self.group, self.data_port)] if self.transport == "multicast" else list(self._clients)
        sock = self._data if self.transport == "multicast" else self._command
        for target in targets:
            try:
                sock.sendto(packet, target)
            except OSError as exc:  # a vanished client or a network hiccup: the next frame tries again
                log.debug("twin: frame %d to %s failed: %s", number, target, exc)
