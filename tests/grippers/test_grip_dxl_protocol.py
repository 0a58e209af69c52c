"""Protocol 2.0 packets: reference vectors, round trips, corruption, garbage and resync."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hw.grippers import dxl_protocol as dxl
from hw.grippers.framing import FrameStream

PROPS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

idents = st.integers(0, dxl.MAX_ID)
instructions = st.sampled_from([i for i in dxl.Instruction if i != dxl.Instruction.STATUS])
payloads = st.binary(max_size=64) | st.lists(st.sampled_from([0xFF, 0xFD, 0x00]), max_size=40).map(bytes)


@st.composite
def packets(draw: st.DrawFn) -> dxl.Packet:
    if draw(st.booleans()):
        return dxl.Packet(draw(idents), dxl.Instruction.STATUS, draw(payloads), draw(st.integers(0, 255)))
    return dxl.Packet(draw(idents), draw(instructions), draw(payloads))


# Packets printed in the ROBOTIS e-Manual (Protocol 2.0 examples).
MANUAL = [
    (dxl.ping(1), "ff ff fd 00 01 03 00 01 19 4e"),
    (dxl.read(1, 132, 4), "ff ff fd 00 01 07 00 02 84 00 04 00 1d 15"),
    (dxl.write(1, 116, (512).to_bytes(4, "little")), "ff ff fd 00 01 09 00 03 74 00 00 02 00 00 ca 89"),
    (dxl.status(1, 0, bytes.fromhex("a6000000")), "ff ff fd 00 01 08 00 55 00 a6 00 00 00 8c c0"),
]


@pytest.mark.parametrize(("packet", "wire"), MANUAL)
def test_encode_matches_the_manual(packet: dxl.Packet, wire: str) -> None:
    assert dxl.encode(packet) == bytes.fromhex(wire)
    res = dxl.scan(bytes.fromhex(wire))
    assert res.frame == packet


def test_crc_check_value() -> None:
    assert dxl.crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value


def test_stuffing_inserts_fd_after_each_header_pattern() -> None:
    assert dxl.stuff(b"\xff\xff\xfd") == b"\xff\xff\xfd\xfd"
    assert dxl.stuff(b"\xff\xff\xff\xfd\x01") == b"\xff\xff\xff\xfd\xfd\x01"
    assert dxl.unstuff(b"\xff\xff\xfd\x01") is None  # an unstuffed header in a body is malformed
    wire = dxl.encode(dxl.write(1, 0x00, b"\xff\xff\xfd\xff\xff\xfd"))
    assert wire[7:].count(b"\xff\xff\xfd\xfd") == 2


@PROPS
@given(st.binary(max_size=80))
def test_unstuff_inverts_stuff(body: bytes) -> None:
    assert dxl.unstuff(dxl.stuff(body)) == body


@PROPS
@given(packets())
def test_round_trip(packet: dxl.Packet) -> None:
    wire = dxl.encode(packet)
    res = dxl.scan(wire)
    assert res.frame == packet
    assert res.consumed == len(wire)
    assert res.skipped == 0


@PROPS
@given(packets(), st.data())
def test_any_single_bit_flip_is_detected(packet: dxl.Packet, data: st.DataObject) -> None:
    wire = bytearray(dxl.encode(packet))
    bit = data.draw(st.integers(0, 8 * len(wire) - 1))
    wire[bit // 8] ^= 1 << (bit % 8)
    assert FrameStream(dxl.scan).feed(wire) == []


@PROPS
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_the_scanner(garbage: bytes) -> None:
    res = dxl.scan(garbage)
    assert 0 <= res.consumed <= len(garbage)
    assert res.need >= 1 or res.frame is not None
    stream = FrameStream(dxl.scan)
    for i in range(0, len(garbage), 7):
        stream.feed(garbage[i : i + 7])
    assert stream.pending <= len(garbage)


@PROPS
@given(st.binary(max_size=120), packets(), st.binary(max_size=40))
def test_resync_finds_the_frame_after_garbage(garbage: bytes, packet: dxl.Packet, tail: bytes) -> None:
    wire = dxl.encode(packet)
    frames = FrameStream(dxl.scan).feed(garbage + wire + tail)
    assert packet in frames


@PROPS
@given(packets(), packets(), st.integers(1, 9))
def test_truncated_frame_does_not_hide_the_next(first: dxl.Packet, second: dxl.Packet, cut: int) -> None:
    a, b = dxl.encode(first), dxl.encode(second)
    stream_bytes = a[: max(1, len(a) - cut)] + b
    # when the bytes cut off equal the next frame's first bytes, the stream holds `first` intact
    assume(not stream_bytes.startswith(a))
    frames = FrameStream(dxl.scan).feed(stream_bytes)
    assert frames[-1:] == [second]


def test_byte_by_byte_feeding_yields_the_frame() -> None:
    wire = dxl.encode(dxl.status(3, 0x80, b"\xff\xff\xfd\x10"))
    stream = FrameStream(dxl.scan)
    got = [f for b in wire for f in stream.feed(bytes([b]))]
    assert got == [dxl.status(3, 0x80, b"\xff\xff\xfd\x10")]
    assert stream.pending == 0


def test_impossible_length_header_is_skipped() -> None:
    good = dxl.encode(dxl.ping(2))
    fake = b"\xff\xff\xfd\x00\x01\xff\xff"  # claims 65535 bytes
    assert FrameStream(dxl.scan).feed(fake + good) == [dxl.ping(2)]


def test_crc_matches_robotis_sdk() -> None:
    sdk = pytest.importorskip("dynamixel_sdk")
    handler = sdk.Protocol2PacketHandler()
    for packet, _ in MANUAL:
        wire = dxl.encode(packet)
        assert handler.updateCRC(0, list(wire), len(wire) - 2) == wire[-2] | (wire[-1] << 8)
    data = bytes(range(256)) * 2
    assert handler.updateCRC(0, list(data), len(data)) == dxl.crc16(data)
