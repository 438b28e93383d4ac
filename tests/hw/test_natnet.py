"""The NatNet parser on packets built by hand from the documented layout, per version, and on
truncated or garbage packets (a typed error with an offset, never IndexError or struct.error)."""

from __future__ import annotations

import contextlib
import pickle
import struct

import numpy as np
import pytest

from shared.errors import EtdeepcError, InputError
from shared.hw import natnet
from shared.hw import natnet_requests as requests
from shared.hw.natnet import NatNetError, parse_frame, parse_version
from shared.hw.natnet_requests import parse_bitstream_reply, parse_server_info

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]


def section(count: int, items: bytes, version: tuple[int, int]) -> bytes:
    """Count, then (NatNet 4.1) the section's byte count, then its items."""
    return struct.pack("<i", count) + (struct.pack("<i", len(items)) if version >= (4, 1) else b"") + items


def body(ident: int, xyz, quat=(0.0, 0.0, 0.0, 1.0), error=0.0005, valid=True) -> bytes:
    return struct.pack("<i", ident) + struct.pack("<3f", *xyz) + struct.pack("<4f", *quat) \
        + struct.pack("<f", error) + struct.pack("<h", 1 if valid else 0)


def frame_packet(version, number=42, bodies=(), timestamp=12.5, suffix=True, extra=True, precision=None) -> bytes:
    """A NAT_FRAMEOFDATA packet: two marker sets, two unlabeled markers, ``bodies``, a skeleton of two
    bones, (4.1) an asset, two labeled markers, a force plate, a device, then the suffix (with the
    precision timestamp if ``precision``; None: from 4.1 on)."""
    marker = struct.pack("<3f", 0.1, 0.2, 0.3)
    payload = struct.pack("<i", number)
    sets = (b"arm\0" + struct.pack("<i", 2) + marker * 2 + b"All\0" + struct.pack("<i", 1) + marker) if extra else b""
    payload += section(2 if extra else 0, sets, version)
    payload += section(2 if extra else 0, marker * 2 if extra else b"", version)
    payload += section(len(bodies), b"".join(bodies), version)
    bones = struct.pack("<ii", 7, 2) + body(70, (1, 1, 1)) + body(71, (2, 2, 2)) if extra else b""
    payload += section(1 if extra else 0, bones, version)
    if version >= (4, 1):
        asset = struct.pack("<ii", 3, 1) + body(30, (3, 3, 3)) + struct.pack("<i", 1) \
            + struct.pack("<i3ffhf", 5, 0, 0, 0, 0.01, 0, 0.0) if extra else b""
        payload += section(1 if extra else 0, asset, version)
    labeled = struct.pack("<i3ffhf", 0x10001, 0.1, 0.2, 0.3, 0.014, 0x08, 0.0001) * 2 if extra else b""
    payload += section(2 if extra else 0, labeled, version)
    plate = struct.pack("<ii", 1, 2) + struct.pack("<i2f", 2, 1.0, 2.0) + struct.pack("<i", 0) if extra else b""
    payload += section(1 if extra else 0, plate, version)
    device = struct.pack("<ii", 9, 1) + struct.pack("<i3f", 3, 1.0, 2.0, 3.0) if extra else b""
    payload += section(1 if extra else 0, device, version)
    if suffix:
        payload += struct.pack("<IId", 0x01020304, 0, timestamp) + struct.pack("<3Q", 1, 2, 3)
        if version >= (4, 1) if precision is None else precision:
            payload += struct.pack("<II", 12, 0)
        payload += struct.pack("<hi", 0, 0)
    return struct.pack("<HH", natnet.NAT_FRAMEOFDATA, len(payload)) + payload


@pytest.mark.parametrize("version", VERSIONS)
def test_a_frame_of_each_version_gives_its_rigid_bodies(version):
    packet = frame_packet(version, bodies=[body(1, (0.01, 0.02, -0.09), (0.0, 0.0, 0.6, 0.8), 0.0005),
                                           body(4, (1.0, 2.0, 3.0), valid=False)])
    frame = parse_frame(packet, version)
    assert frame.number == 42 and frame.timestamp_s == 12.5
    assert sorted(frame.rigid_bodies) == [1, 4]
    tip = frame.rigid_bodies[1]
    np.testing.assert_allclose(tip.position_m, [0.01, 0.02, -0.09], rtol=1e-6)
    np.testing.assert_allclose(tip.quaternion, [0.0, 0.0, 0.6, 0.8], rtol=1e-6)  # qx qy qz qw
    assert tip.tracking_valid and tip.mean_error_m == pytest.approx(0.0005)
    assert not frame.rigid_bodies[4].tracking_valid


@pytest.mark.parametrize("version", VERSIONS)
def test_a_frame_without_other_content_or_suffix(version):
    frame = parse_frame(frame_packet(version, number=3, bodies=[body(2, (0, 0, 0))], suffix=False, extra=False),
                        version)
    assert frame.number == 3 and list(frame.rigid_bodies) == [2] and frame.timestamp_s is None


def test_a_41_frame_read_as_40_and_back_does_not_parse():
    """The versions differ: 4.1's byte counts shift every field after the frame number."""
    with pytest.raises(NatNetError):
        parse_frame(frame_packet((4, 1), bodies=[body(1, (0, 0, 0))]), (4, 0))
    with pytest.raises(NatNetError):
        parse_frame(frame_packet((4, 0), bodies=[body(1, (0, 0, 0))]), (4, 1))


@pytest.mark.parametrize("version", VERSIONS)
def test_every_truncation_is_a_typed_error_with_an_offset(version):
    packet = frame_packet(version, bodies=[body(1, (0.01, 0.02, -0.09))])
    for cut in range(len(packet) - 1):
        short = packet[:cut]
        if cut >= 4:  # keep the header honest about the shorter payload: the content itself is cut
            short = struct.pack("<HH", natnet.NAT_FRAMEOFDATA, cut - 4) + packet[4:cut]
        try:
            frame = parse_frame(short, version)
        except NatNetError as exc:
            assert 0 <= exc.offset <= cut and "at byte" in str(exc)
        else:  # only a frame cut exactly after its sections (no suffix) or in its end tag parses
            assert (frame.timestamp_s is None) if cut < len(packet) - 4 else (frame.timestamp_s == 12.5), cut


def test_a_header_that_promises_more_than_the_packet_carries():
    packet = frame_packet((3, 0), bodies=[body(1, (0, 0, 0))])
    with pytest.raises(NatNetError, match="declares .* payload bytes") as info:
        parse_frame(packet[:-10], (3, 0))
    assert info.value.offset == 2


def test_counts_and_byte_counts_that_do_not_add_up():
    packet = bytearray(frame_packet((3, 0), bodies=[body(1, (0, 0, 0))], extra=False))
    struct.pack_into("<i", packet, 8, -1)  # marker set count
    with pytest.raises(NatNetError, match="marker sets count -1") as info:
        parse_frame(bytes(packet), (3, 0))
    assert info.value.offset == 8
    packet = bytearray(frame_packet((4, 1), bodies=[body(1, (0, 0, 0))], extra=False))
    rigid_bytes_at = 4 + 4 + 8 + 8 + 4  # header, number, two empty sized sections, the body count
    struct.pack_into("<i", packet, rigid_bytes_at, 40)  # one body is 38 bytes
    with pytest.raises(NatNetError, match="rigid bodies"):
        parse_frame(bytes(packet), (4, 1))
    struct.pack_into("<i", packet, rigid_bytes_at - 4, 10**6)  # a count no packet can hold
    with pytest.raises(NatNetError, match="rigid bodies count 1000000 does not fit"):
        parse_frame(bytes(packet), (4, 1))


def test_a_marker_set_name_without_its_zero():
    payload = struct.pack("<ii", 1, 1) + b"armname"
    with pytest.raises(NatNetError, match="no terminating zero") as info:
        parse_frame(struct.pack("<HH", 7, len(payload)) + payload, (3, 0))
    assert info.value.offset == 12


@pytest.mark.parametrize("garbage", [b"", b"\x07", b"\x07\x00", b"\x01\x00\x05\x00abc", bytes(range(256)),
                                     b"\xff" * 40, b"\x07\x00\x08\x00" + b"\xff" * 8])
def test_garbage_is_a_typed_error(garbage):
    with pytest.raises(NatNetError):
        parse_frame(garbage, (4, 1))
    with pytest.raises(NatNetError):
        parse_server_info(garbage)


def test_random_packets_never_escape_as_other_errors():
    rng = np.random.default_rng(7)
    good = frame_packet((4, 1), bodies=[body(1, (0, 0, 0))])
    for _ in range(300):
        packet = bytearray(good)
        for at in rng.integers(4, len(packet), 3):
            packet[at] = int(rng.integers(256))
        with contextlib.suppress(NatNetError):  # anything else escaping fails the test
            parse_frame(bytes(packet), (4, 1))


def test_the_error_is_an_etdeepc_error_that_pickles():
    with pytest.raises(EtdeepcError) as info:
        parse_frame(b"\x07\x00", (3, 0))
    copy = pickle.loads(pickle.dumps(info.value))
    assert isinstance(copy, NatNetError) and copy.offset == info.value.offset and str(copy) == str(info.value)


def test_a_packet_of_another_kind_is_not_a_frame():
    with pytest.raises(NatNetError, match="message id 1 where 7"):
        parse_frame(struct.pack("<HH", 1, 0), (3, 0))


def server_info_packet(natnet_version=(4, 1, 0, 0), connection=True) -> bytes:
    payload = b"Motive".ljust(256, b"\0") + bytes([3, 1, 2, 0]) + bytes(natnet_version)
    if connection:
        payload += struct.pack("<QHB", 10_000_000, 1511, 1) + bytes([239, 255, 42, 99])
    return struct.pack("<HH", natnet.NAT_SERVERINFO, len(payload)) + payload


def test_server_info_with_and_without_the_connection_fields():
    info = parse_server_info(server_info_packet())
    assert (info.app_name, info.app_version, info.natnet_version) == ("Motive", (3, 1, 2, 0), (4, 1, 0, 0))
    assert (info.version, info.data_port, info.multicast, info.multicast_group) == ((4, 1), 1511, True, "239.255.42.99")
    short = parse_server_info(server_info_packet((3, 0, 0, 0), connection=False))
    assert short.version == (3, 0) and short.data_port is None
    with pytest.raises(NatNetError, match="declares 279 payload bytes"):
        parse_server_info(server_info_packet()[:100])
    with pytest.raises(NatNetError, match="server info .name and versions.: needs 264 bytes, 96 left"):
        parse_server_info(struct.pack("<HH", natnet.NAT_SERVERINFO, 96) + server_info_packet()[4:100])


def test_the_connect_request_is_laid_out_as_the_sdk_python_sample_sends_it():
    connect = requests.connect_request("etdeepc")
    ident, size = struct.unpack_from("<HH", connect)
    payload = connect[4:]
    assert ident == natnet.NAT_CONNECT and size == len(payload) == 271
    assert payload[:256].rstrip(b"\0") == b"etdeepc"
    assert payload[256:264] == bytes(8)  # application and NatNet versions: zero, as in both SDK samples
    assert payload[264] == 0  # sConnectionOptions.subscribedDataOnly: no
    assert payload[265:269] == bytes(4)  # BitstreamVersion 0.0.0.0: the server keeps its own bitstream
    assert payload[269:] == bytes(2)  # the rest of the sample's 270-byte array and its closing zero
    assert natnet.message_id(connect) == natnet.NAT_CONNECT


def test_the_bitstream_query_and_the_keep_alive():
    assert requests.bitstream_request() == struct.pack("<HH", natnet.NAT_REQUEST, 10) + b"Bitstream\0"
    assert requests.request_text(requests.bitstream_request()) == "Bitstream"
    assert requests.keep_alive_request() == struct.pack("<HH", natnet.NAT_KEEPALIVE, 0)


def response(payload: bytes) -> bytes:
    return struct.pack("<HH", natnet.NAT_RESPONSE, len(payload)) + payload


def test_bitstream_replies():
    assert parse_bitstream_reply(response(b"Bitstream,4.1\0")) == (4, 1)
    assert parse_bitstream_reply(response(b"Bitstream,3.1.0.0\0")) == (3, 1)
    assert parse_bitstream_reply(response(struct.pack("<i", 0))) is None  # a command's result code
    assert parse_bitstream_reply(response(struct.pack("<i", 0x01010101))) is None  # one with no zero byte
    assert parse_bitstream_reply(response(b"FrameRate,120\0")) is None  # another command's answer
    for bad, why in ((b"Bitstream,four\0", "names no version"), (b"Bitstream,4\0", "names no version"),
                     (b"Bitstream,4.1", "no terminating zero")):
        with pytest.raises(NatNetError, match=why):
            parse_bitstream_reply(response(bad))
    with pytest.raises(NatNetError, match="message id 1 where 3"):
        parse_bitstream_reply(server_info_packet())


@pytest.mark.parametrize("precision", [False, True])
def test_a_40_frame_with_or_without_the_precision_timestamp(precision):
    packet = frame_packet((4, 0), bodies=[body(3, (0.5, 0.25, -1.0))], precision=precision)
    frame = parse_frame(packet, (4, 0))
    assert frame.timestamp_s == 12.5 and frame.rigid_bodies[3].position_m.tolist() == [0.5, 0.25, -1.0]
    if precision:  # the same bytes read as 4.1 (sized sections) do not parse
        with pytest.raises(NatNetError):
            parse_frame(packet, (4, 1))
    else:  # while a 4.1 frame must carry the precision timestamp
        with pytest.raises(NatNetError, match="precision timestamp"):
            parse_frame(frame_packet((4, 1), precision=False), (4, 1))


def test_versions():
    assert [parse_version(v) for v in ("3.0", "3.1", "4.0", "4.1")] == VERSIONS
    for bad in ("2.9", "4.2", "four", "4"):
        with pytest.raises(InputError) as info:
            parse_version(bad)
        assert info.value.field == "natnet_version"
    with pytest.raises(InputError):
        parse_frame(frame_packet((3, 0)), (2, 9))
