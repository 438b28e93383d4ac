"""The socket side of NatNet: :class:`NatNetReader` receives an OptiTrack server's frames.

By multicast it joins the group on a local interface and reads the data port; by unicast it sends
NAT_CONNECT from its own socket to the server's command port, on which the server then streams
the frames, and sends a keep-alive every ``keepalive_s``. With ``version="auto"`` it first asks the
command port: NAT_CONNECT for the server info (its native NatNet version), then the ``Bitstream``
query for the version it streams, which Motive may be set to stream lower. It reads the frames
in the bitstream version; a server that does not answer the query (older ones) is read in its
server-info version. Given a version, in unicast it asks the same and warns if the server streams
another. A thread parses the packets; malformed ones are logged and counted, never fatal; :meth:`NatNetReader.newest`
hands out the newest frame.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Literal

from shared.errors import EtdeepcError
from shared.hw import natnet
from shared.hw import natnet_requests as requests
from shared.hw.udp_thread import UdpThread

log = logging.getLogger(__name__)

RESEND_S = 0.25  # how often an unanswered NAT_CONNECT or bitstream query is sent again
WARN_EVERY = 1000  # after the first, one malformed packet in this many is logged as a warning


class NatNetLinkError(EtdeepcError):
    """The NatNet server could not be reached, or its sockets could not be opened."""


class NatNetReader(UdpThread):
    """Receive NatNet frames: a context manager with a receiving thread.

    Args:
        version: "auto" (ask the server) or a supported version such as "4.1".
        transport: "multicast" or "unicast".
        server: address of the NatNet server (its command port answers the version query; in
            unicast it streams to us).
        command_port: the server's command port.
        group: multicast group; data_port: multicast data port (0: any, for tests).
        interface: local IPv4 address receiving the frames ("0.0.0.0": the kernel's choice).
        keepalive_s: period of the unicast keep-alives, s.
        connect_timeout_s: how long the version query waits for NAT_SERVERINFO, s.
        bitstream_timeout_s: how long it then waits for the reply to the ``Bitstream`` query, s
            (a server that answers NAT_UNRECOGNIZED_REQUEST ends the wait at once).
    """

    def __init__(self, *, version: str = "auto", transport: Literal["multicast", "unicast"] = "multicast",
                 server: str = "127.0.0.1", command_port: int = natnet.COMMAND_PORT,
                 group: str = natnet.MULTICAST_GROUP, data_port: int = natnet.DATA_PORT, interface: str = "0.0.0.0",
                 keepalive_s: float = 1.0, connect_timeout_s: float = 2.0, bitstream_timeout_s: float = 1.0) -> None:
        super().__init__("natnet reader")
        self.given = None if version == "auto" else natnet.parse_version(version)
        self.transport, self.server, self.command_port = transport, server, command_port
        self.group, self.data_port, self.interface = group, data_port, interface
        self.keepalive_s, self.connect_timeout_s = keepalive_s, connect_timeout_s
        self.bitstream_timeout_s = bitstream_timeout_s
        self.version: tuple[int, int] | None = self.given
        self.server_info: requests.ServerInfo | None = None
        self.bitstream: tuple[int, int] | None = None  # what the server says it streams, if it says
        self._asking_until: float | None = None  # while the bitstream query is unanswered: until when
        self.frames = self.malformed = self.ignored = 0
        self._cond = threading.Condition()
        self._frame: natnet.Frame | None = None
        self._taken = self._seq = 0

    @property
    def local_address(self) -> tuple[str, int]:
        """Address of the socket that talks to the command port (and, in unicast, receives the frames)."""
        if self._command is None:
            raise NatNetLinkError("the NatNet reader is not open: use it as a context manager")
        return self._command.getsockname()

    def newest(self, timeout_s: float) -> natnet.Frame | None:
        """The newest frame not handed out yet, waiting up to ``timeout_s`` s; None if none came."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._seq > self._taken, timeout_s):
                return None
            self._taken = self._seq
            return self._frame

    def _open(self) -> None:
        """Bind the sockets, then ask the server for its version (auto) or, in unicast, connect and ask."""
        self._bind()
        if self.given is None:
            self._discover()
        elif self.transport == "unicast":
            self._send(requests.connect_request())
            self._send(requests.bitstream_request())
            self._asking_until = time.monotonic() + self.bitstream_timeout_s

    def _bind(self) -> None:
        try:
            self._command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._command.bind((self.interface, 0))
            if self.transport == "multicast":
                self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # other clients on this host
                self._data.bind((self.group, self.data_port))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                      socket.inet_aton(self.group) + socket.inet_aton(self.interface))
        except OSError as exc:
            where = (f"join {self.group}:{self.data_port} on interface {self.interface}"
                     if self._command is not None and self.transport == "multicast" else f"bind {self.interface}")
            raise NatNetLinkError(f"cannot {where}: {exc.strerror or exc}") from None

    def _send(self, packet: bytes) -> None:
        try:
            self._command.sendto(packet, (self.server, self.command_port))
        except OSError as exc:  # e.g. no route: the keep-alive loop tries again
            log.warning("NatNet request to %s:%d failed: %s", self.server, self.command_port, exc.strerror or exc)

    def _discover(self) -> None:
        """Ask the command port for its NAT_SERVERINFO, then for its bitstream; take the bitstream
        version, or the server info's when the server does not answer that query."""
        if not self._ask(requests.connect_request(), lambda: self.server_info is not None, self.connect_timeout_s):
            raise NatNetLinkError(f"no NAT_SERVERINFO from {self.server}:{self.command_port} within "
                                  f"{self.connect_timeout_s:g} s: is Motive streaming and the server address "
                                  f"right? (or give the NatNet version)")
        info = self.server_info
        self._asking_until = time.monotonic() + self.bitstream_timeout_s
        self._ask(requests.bitstream_request(), lambda: self._asking_until is None, self.bitstream_timeout_s)
        self._asking_until = None
        version, what = (self.bitstream, "its bitstream") if self.bitstream is not None else (info.version, "")
        if not what:
            log.info("NatNet server %s does not answer the bitstream query: reading it in the NatNet %d.%d "
                     "of its server info", info.app_name, *info.version)
        if version not in natnet.SUPPORTED_VERSIONS:
            raise NatNetLinkError(f"{info.app_name} streams NatNet {version[0]}.{version[1]}"
                                  f"{' (' + what + ')' if what else ''}; supported: {natnet.SUPPORTED}")
        self.version = version
        log.info("NatNet server %s %s (native NatNet %d.%d) streams NatNet %d.%d", info.app_name,
                 ".".join(map(str, info.app_version)), *info.version, *version)

    def _ask(self, request: bytes, answered: Callable[[], bool], timeout_s: float) -> bool:
        """Send ``request`` every RESEND_S s until ``answered()`` or ``timeout_s`` s; whether it was."""
        deadline = time.monotonic() + timeout_s
        sent_at = -RESEND_S
        while (now := time.monotonic()) < deadline:
            if now - sent_at >= RESEND_S:
                self._send(request)
                sent_at = now
            ready, _, _ = select.select([self._command], [], [], max(0.0, min(deadline, sent_at + RESEND_S) - now))
            if ready:
                try:
                    self._handle(self._command.recv(65536))
                except OSError as exc:  # e.g. an ICMP "port unreachable": asked again at the next resend
                    log.debug("NatNet receive: %s", exc)
            if answered():
                return True
        return False

    def _serve(self) -> None:
        sockets = [s for s in (self._command, self._data) if s is not None]
        alive_at = time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select(sockets, [], [], 0.1)
            for sock in ready:
                try:
                    packet = sock.recv(65536)
                except OSError as exc:  # e.g. an ICMP "port unreachable" answered a keep-alive
                    log.debug("NatNet receive: %s", exc)
                    continue
                self._handle(packet)
            if self.transport == "unicast" and time.monotonic() - alive_at >= self.keepalive_s:
                self._send(requests.keep_alive_request())
                alive_at = time.monotonic()
            if self._asking_until is not None and time.monotonic() >= self._asking_until:
                self._bitstream_unknown()

    def _handle(self, packet: bytes) -> None:
        try:
            ident = natnet.message_id(packet)
            if ident == natnet.NAT_FRAMEOFDATA and self.version is not None:
                frame = natnet.parse_frame(packet, self.version)
                with self._cond:
                    self._frame, self._seq = frame, self._seq + 1
                    self.frames += 1
                    self._cond.notify_all()
            elif ident == natnet.NAT_SERVERINFO:
                self.server_info = requests.parse_server_info(packet)
            elif ident == natnet.NAT_RESPONSE and (bitstream := requests.parse_bitstream_reply(packet)):
                if self.given is None and self.version is not None and bitstream != self.version:
                    self._switch(bitstream)  # a reply that came after the wait for it: the server knows best
                elif self.version is not None:  # given: checked, never overridden
                    self._check_streamed(bitstream, "its bitstream reply")
                self.bitstream, self._asking_until = bitstream, None  # after the check: once seen, it is done
            elif ident == natnet.NAT_UNRECOGNIZED_REQUEST and self._asking_until is not None:
                self._bitstream_unknown()  # the query is all we ask that a server may not know
            else:
                self.ignored += 1
        except natnet.NatNetError as exc:
            self.malformed += 1
            if self.malformed % WARN_EVERY == 1:
                log.warning("malformed NatNet packet (%d so far, the others are not logged): %s", self.malformed, exc)

    def _switch(self, bitstream: tuple[int, int]) -> None:
        """Read the frames in ``bitstream`` from now on (auto mode, a late bitstream reply); an unsupported one
        is warned of and the version kept."""
        if bitstream not in natnet.SUPPORTED_VERSIONS:
            log.warning("the server's late bitstream reply says NatNet %d.%d, which is not supported (%s): frames "
                        "are still read as %d.%d", *bitstream, natnet.SUPPORTED, *self.version)
            return
        log.info("the server's bitstream reply came late: reading its frames as NatNet %d.%d, not %d.%d",
                 *bitstream, *self.version)
        with self._cond:
            self.version = bitstream

    def _bitstream_unknown(self) -> None:
        """The bitstream query went unanswered or unrecognized: a given version is checked against the server info."""
        self._asking_until = None
        if self.given is not None and self.server_info is not None:
            self._check_streamed(self.server_info.version, "its server info")

    def _check_streamed(self, streamed: tuple[int, int], source: str) -> None:
        """Warn when what the server says it streams is not the version the frames are read in."""
        if streamed != self.version:
            log.warning("the server says it streams NatNet %d.%d (%s), but %d.%d was %s: frames may not parse",
                        *streamed, source, *self.version, "given" if self.given is not None else "taken")
