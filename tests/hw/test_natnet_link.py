"""The NatNet twin and the reader over real UDP on 127.0.0.1: unicast, multicast on loopback, the
version queries (server info, bitstream), keep-alives, and malformed packets that are counted, not fatal."""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time

import numpy as np
import pytest

from shared.errors import InputError
from shared.hw import natnet
from shared.hw import natnet_requests as requests
from shared.hw.natnet_pose import TipTracker
from shared.hw.natnet_reader import NatNetLinkError, NatNetReader
from shared.hw.natnet_requests import bitstream_request
from shared.hw.natnet_twin import NatNetTwin, encode_frame

TIP_MM = (12.0, -7.5, -90.0)
LOOPBACK = "127.0.0.1"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


def unicast_reader(twin: NatNetTwin, **fields) -> NatNetReader:
    return NatNetReader(transport="unicast", server=LOOPBACK, command_port=twin.command_port, interface=LOOPBACK,
                        **fields)


def frame_after(reader: NatNetReader, number: int, timeout_s: float = 3.0) -> natnet.Frame:
    """The first frame numbered above ``number`` (bounded wait)."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        frame = reader.newest(left)
        if frame is not None and frame.number > number:
            return frame
    raise AssertionError(f"no frame after {number} within {timeout_s} s")


@pytest.mark.parametrize("version", ["3.0", "3.1", "4.0", "4.1"])
def test_unicast_discovers_the_version_and_streams_the_tip(version):
    with NatNetTwin(lambda: TIP_MM, version=version) as twin, unicast_reader(twin) as reader:
        assert reader.version == natnet.parse_version(version)
        assert reader.server_info.app_name == "NatNetTwin" and reader.server_info.multicast is False
        first = frame_after(reader, 0)
        second = frame_after(reader, first.number)
        assert second.timestamp_s > first.timestamp_s >= 0
        tip = second.rigid_bodies[1]
        np.testing.assert_allclose(tip.position_m * 1000, TIP_MM, atol=1e-4)  # float32 on the wire
        assert tip.tracking_valid and list(tip.quaternion) == [0, 0, 0, 1]
        assert reader.malformed == 0 and twin.clients() == [reader.local_address]


def test_a_given_version_needs_no_query_and_the_body_can_go_untracked_or_missing():
    with NatNetTwin(lambda: TIP_MM, version="3.1", rigid_body_id=5) as twin, \
            unicast_reader(twin, version="3.1") as reader:
        assert frame_after(reader, 0).rigid_bodies[5].tracking_valid
        last = twin.set_body("untracked")
        assert not frame_after(reader, last).rigid_bodies[5].tracking_valid
        last = twin.set_body("missing")
        assert frame_after(reader, last).rigid_bodies == {}
        last = twin.set_body("tracked")
        assert frame_after(reader, last).rigid_bodies[5].tracking_valid


def test_multicast_on_loopback():
    """The kernel here delivers multicast on lo when the sender picks 127.0.0.1 as its interface."""
    port = free_udp_port()
    with NatNetTwin(lambda: TIP_MM, version="4.1", transport="multicast", data_port=port) as twin, \
            NatNetReader(transport="multicast", server=LOOPBACK, command_port=twin.command_port, data_port=port,
                         interface=LOOPBACK) as reader, \
            NatNetReader(version="4.1", transport="multicast", data_port=port, interface=LOOPBACK) as second:
        assert reader.server_info.multicast and reader.server_info.data_port == port
        for client in (reader, second):  # both clients of the group get the stream
            np.testing.assert_allclose(frame_after(client, 0).rigid_bodies[1].position_m * 1000, TIP_MM, atol=1e-4)


def test_the_tracker_maps_axes_and_offset_of_a_streamed_frame():
    with NatNetTwin(lambda: TIP_MM) as twin, unicast_reader(twin) as reader:
        frame = frame_after(reader, 0)
    pose = TipTracker(1, "y,-x,z", (1.0, 2.0, 3.0)).pose(frame, 4, 9)
    assert (pose.x_mm, pose.y_mm, pose.z_mm) == pytest.approx((-7.5 + 1, -12.0 + 2, -90.0 + 3), abs=1e-3)
    assert (pose.episode, pose.step, pose.frame, pose.source) == (4, 9, frame.number, "natnet")


def test_the_noise_is_seeded():
    def packets(seed):
        twin = NatNetTwin(lambda: TIP_MM, noise_mm=0.5, seed=seed)
        return [twin.packet(n, n / 120) for n in range(1, 4)]

    assert packets(3) == packets(3) != packets(4)
    frame = natnet.parse_frame(packets(3)[0], (4, 1))
    offset_mm = frame.rigid_bodies[1].position_m * 1000 - TIP_MM
    assert 0 < np.abs(offset_mm).max() < 5 * 0.5


class FakeServer:
    """A bare UDP socket on loopback standing in for the server's command port."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.port = self.sock.getsockname()[1]

    def recv(self, timeout_s: float = 2.0) -> tuple[bytes, tuple[str, int]]:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        assert ready, f"nothing reached the server within {timeout_s} s"
        return self.sock.recvfrom(65536)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def server():
    fake = FakeServer()
    yield fake
    fake.close()


def test_malformed_packets_are_counted_and_the_next_frame_still_arrives(server, caplog):
    with NatNetReader(version="3.0", transport="unicast", server=LOOPBACK, command_port=server.port,
                      interface=LOOPBACK, keepalive_s=0.05) as reader:
        connect, client = server.recv()
        assert natnet.message_id(connect) == natnet.NAT_CONNECT and client == reader.local_address
        assert server.recv()[0] == requests.bitstream_request()  # asked once, unanswered here
        for junk in (b"\x07", b"\x07\x00\xff\x00short", struct.pack("<HHi", 7, 4, -3)):
            server.sock.sendto(junk, client)
        server.sock.sendto(encode_frame(8, (3, 0), 1, (0.1, 0.2, 0.3), "tracked", 1.0), client)
        frame = reader.newest(2.0)
        assert frame is not None and frame.number == 8
        assert reader.malformed == 3 and reader.frames == 1
        kinds = {natnet.message_id(server.recv()[0]) for _ in range(3)}
        assert kinds == {natnet.NAT_KEEPALIVE}  # the keep-alives go on, every 50 ms here
    warnings = [r.getMessage() for r in caplog.records if "malformed NatNet packet" in r.getMessage()]
    assert len(warnings) == 1 and "(at byte" in warnings[0]  # one line, not one per packet


def test_a_server_that_does_not_answer_the_version_query(server):
    started = time.monotonic()
    reader = NatNetReader(transport="unicast", server=LOOPBACK, command_port=server.port, interface=LOOPBACK,
                          connect_timeout_s=0.3)
    with pytest.raises(NatNetLinkError, match=f"no NAT_SERVERINFO from 127.0.0.1:{server.port} within 0.3 s"), reader:
        pass
    assert time.monotonic() - started < 2.0
    assert natnet.message_id(server.recv()[0]) == natnet.NAT_CONNECT  # asked, more than once maybe


def test_a_server_of_an_unsupported_version_is_refused(server):
    payload = b"Motive".ljust(256, b"\0") + bytes([3, 2, 0, 0]) + bytes([4, 2, 0, 0])
    reader = NatNetReader(transport="unicast", server=LOOPBACK, command_port=server.port, interface=LOOPBACK,
                          bitstream_timeout_s=0.3)

    def answer():
        _, client = server.recv()
        server.sock.sendto(struct.pack("<HH", natnet.NAT_SERVERINFO, len(payload)) + payload, client)

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    with pytest.raises(NatNetLinkError, match=r"streams NatNet 4.2; supported: 3.0, 3.1, 4.0, 4.1"), reader:
        pass
    thread.join(5)


def test_an_interface_that_is_not_on_this_host():
    reader = NatNetReader(version="4.1", transport="unicast", interface="203.0.113.250")  # a documentation address
    with pytest.raises(NatNetLinkError, match="cannot bind 203.0.113.250"), reader:
        pass


def wait_for(condition, timeout_s: float = 3.0) -> bool:
    """Poll ``condition`` until it holds or ``timeout_s`` s pass (for what a thread sets on its own)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_auto_reads_the_bitstream_version_not_the_native_one(caplog):
    """Motive on NatNet 4.1 set to stream 3.1: its 3.1 frames read as 4.1 would not parse."""
    caplog.set_level(logging.INFO, logger="shared.hw.natnet_reader")
    started = time.monotonic()
    with NatNetTwin(lambda: TIP_MM, version="4.1", bitstream="3.1") as twin, \
            unicast_reader(twin, bitstream_timeout_s=5.0) as reader:
        assert time.monotonic() - started < 2.0  # the reply ends the wait, well before its 5 s
        assert reader.server_info.version == (4, 1) and reader.bitstream == reader.version == (3, 1)
        second = frame_after(reader, frame_after(reader, 0).number)
        np.testing.assert_allclose(second.rigid_bodies[1].position_m * 1000, TIP_MM, atol=1e-4)
        assert reader.malformed == 0
    assert "(native NatNet 4.1) streams NatNet 3.1" in caplog.text


def test_a_late_bitstream_reply_switches_an_auto_reader_to_it(caplog):
    """A busy Motive answers after the wait: the frames it streams are read in the version it names."""
    caplog.set_level(logging.INFO, logger="shared.hw.natnet_reader")
    with NatNetTwin(lambda: TIP_MM, version="4.1", bitstream="3.1", bitstream_delay_s=0.6) as twin, \
            unicast_reader(twin, bitstream_timeout_s=0.2) as reader:
        assert reader.version == (4, 1)  # the server info's, for now
        deadline = time.monotonic() + 5.0
        while reader.version != (3, 1) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert reader.version == (3, 1)
        malformed = reader.malformed
        frame = frame_after(reader, frame_after(reader, 0).number)
        np.testing.assert_allclose(frame.rigid_bodies[1].position_m * 1000, TIP_MM, atol=1e-4)
        assert reader.malformed == malformed  # none since the switch
    assert "reply came late: reading its frames as NatNet 3.1, not 4.1" in caplog.text


def test_a_bitstream_query_alone_makes_no_client():
    with NatNetTwin(lambda: TIP_MM, version="4.1") as twin, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        sock.sendto(bitstream_request(), (LOOPBACK, twin.command_port))
        assert sock.recv(65536)[:2] == struct.pack("<H", natnet.NAT_RESPONSE)
        assert twin.clients() == []


@pytest.mark.parametrize("reply", ["unrecognized", "silent"])
def test_a_server_that_does_not_answer_the_bitstream_query_is_read_in_its_server_info_version(reply, caplog):
    caplog.set_level(logging.INFO, logger="shared.hw.natnet_reader")
    timeout_s = 5.0 if reply == "unrecognized" else 0.3
    started = time.monotonic()
    with NatNetTwin(lambda: TIP_MM, version="3.1", bitstream_reply=reply) as twin, \
            unicast_reader(twin, bitstream_timeout_s=timeout_s) as reader:
        entered_s = time.monotonic() - started
        assert reader.bitstream is None and reader.version == (3, 1)
        assert frame_after(reader, 0).rigid_bodies[1].tracking_valid and reader.malformed == 0
    if reply == "unrecognized":
        assert entered_s < 2.0  # NAT_UNRECOGNIZED_REQUEST ends the wait, well before its 5 s
    else:
        assert 0.3 <= entered_s < 2.0
    infos = [r for r in caplog.records if "does not answer the bitstream query" in r.getMessage()]
    assert len(infos) == 1 and infos[0].levelno == logging.INFO
    assert "NatNet 3.1 of its server info" in infos[0].getMessage()


def test_a_native_version_beyond_ours_is_fine_when_the_bitstream_is_supported(server):
    payload = b"Motive".ljust(256, b"\0") + bytes([3, 2, 0, 0]) + bytes([4, 2, 0, 0])
    reader = NatNetReader(transport="unicast", server=LOOPBACK, command_port=server.port, interface=LOOPBACK)

    def answer():
        _, client = server.recv()
        server.sock.sendto(struct.pack("<HH", natnet.NAT_SERVERINFO, len(payload)) + payload, client)
        assert server.recv()[0] == requests.bitstream_request()
        server.sock.sendto(struct.pack("<HH", natnet.NAT_RESPONSE, 18) + b"Bitstream,4.1.0.0\0", client)

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    with reader:
        assert reader.server_info.version == (4, 2) and reader.version == (4, 1)
    thread.join(5)


@pytest.mark.parametrize(("twin_fields", "given", "warned"), [
    ({"version": "4.1"}, "3.1", "streams NatNet 4.1 (its bitstream reply), but 3.1 was given"),
    ({"version": "4.1", "bitstream": "3.1"}, "3.1", None),  # native 4.1, streaming what was given
    ({"version": "3.0", "bitstream_reply": "unrecognized"}, "4.1",
     "streams NatNet 3.0 (its server info), but 4.1 was given"),
])
def test_a_given_version_the_server_does_not_stream_is_warned_of(twin_fields, given, warned, caplog):
    caplog.set_level(logging.INFO, logger="shared.hw.natnet_reader")
    with NatNetTwin(lambda: TIP_MM, **twin_fields) as twin, unicast_reader(twin, version=given) as reader:
        assert wait_for((lambda: warned in caplog.text) if warned else (lambda: reader.bitstream is not None))
        assert reader.version == parse(given)
    warnings = [r.getMessage() for r in caplog.records
                if r.levelno == logging.WARNING and "server says" in r.getMessage()]
    if warned is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and warned in warnings[0] and "frames may not parse" in warnings[0]


def parse(version: str) -> tuple[int, int]:
    return natnet.parse_version(version)


def test_the_twin_refuses_a_bitstream_above_its_version():
    with pytest.raises(InputError) as info:
        NatNetTwin(lambda: TIP_MM, version="3.1", bitstream="4.1")
    assert info.value.field == "bitstream"
    with pytest.raises(InputError) as info:
        NatNetTwin(lambda: TIP_MM, bitstream_reply="maybe")
    assert info.value.field == "bitstream_reply"
