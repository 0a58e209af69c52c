"""Modbus RTU frames: Robotiq manual vectors, round trips, corruption, garbage and resync."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw.grippers import modbus_rtu as mb
from hw.grippers import robotiq_map as rq
from hw.grippers.framing import FrameStream

PROPS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

slaves = st.integers(1, 247)
addresses = st.integers(0, 0xFFFF)
registers = st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=20)


@st.composite
def requests(draw: st.DrawFn) -> mb.Frame:
    kind = draw(st.sampled_from(["read", "write", "single"]))
    slave, addr = draw(slaves), draw(addresses)
    if kind == "read":
        return mb.read_registers(slave, addr, draw(st.integers(1, 125)), function=draw(st.sampled_from([3, 4])))
    if kind == "write":
        return mb.write_registers(slave, addr, draw(registers))
    return mb.write_register(slave, addr, draw(st.integers(0, 0xFFFF)))


@st.composite
def responses(draw: st.DrawFn) -> mb.Frame:
    kind = draw(st.sampled_from(["regs", "write", "exception"]))
    slave = draw(slaves)
    if kind == "regs":
        return mb.registers_response(slave, draw(st.sampled_from([3, 4])), draw(registers))
    if kind == "write":
        return mb.Frame(slave, mb.WRITE_MULTIPLE, draw(st.binary(min_size=4, max_size=4)))
    return mb.exception_response(slave, draw(st.sampled_from([3, 4, 6, 16])), draw(st.integers(1, 6)))


# Frames printed in the Robotiq 2F-85/140 manual (Modbus RTU example).
MANUAL = [
    (mb.write_registers(9, rq.OUTPUT_BASE, [0, 0, 0]), "09 10 03 e8 00 03 06 00 00 00 00 00 00 73 30"),
    (mb.write_registers(9, rq.OUTPUT_BASE, [0x0100, 0, 0]), "09 10 03 e8 00 03 06 01 00 00 00 00 00 72 e1"),
    (mb.read_registers(9, rq.INPUT_BASE, 1), "09 03 07 d0 00 01 85 cf"),
    (mb.write_registers(9, rq.OUTPUT_BASE, [0x0900, 0x00FF, 0xFFFF]), "09 10 03 e8 00 03 06 09 00 00 ff ff ff 42 29"),
]
MANUAL_RESPONSES = [
    (mb.registers_response(9, 3, [0x1100]), "09 03 02 11 00 55 d5"),  # activation in progress
    (mb.registers_response(9, 3, [0x3100]), "09 03 02 31 00 4c 15"),  # activation complete
]


@pytest.mark.parametrize(("frame", "wire"), MANUAL)
def test_requests_match_the_manual(frame: mb.Frame, wire: str) -> None:
    assert mb.encode(frame) == bytes.fromhex(wire)
    assert mb.scan_request(bytes.fromhex(wire)).frame == frame


@pytest.mark.parametrize(("frame", "wire"), MANUAL_RESPONSES)
def test_responses_match_the_manual(frame: mb.Frame, wire: str) -> None:
    assert mb.encode(frame) == bytes.fromhex(wire)
    assert mb.scan_response(bytes.fromhex(wire), slave=9, function=3).frame == frame


def test_crc_check_value() -> None:
    assert mb.crc16(b"123456789") == 0x4B37  # CRC-16/MODBUS check value


def test_manual_status_decodes() -> None:
    st_ = rq.Status.from_registers([0x3100, 0, 0])
    assert st_.act and st_.sta == rq.Sta.ACTIVE and st_.obj == rq.Obj.MOVING
    st_ = rq.Status.from_registers([0xB900, 0x00FF, 0xBD00])  # "object detected while closing"
    assert st_.obj == rq.Obj.CONTACT_CLOSING and st_.gto and st_.position == 0xBD and st_.position_request == 0xFF
    assert rq.Status.from_registers(st_.registers()) == st_


@PROPS
@given(requests())
def test_request_round_trip(frame: mb.Frame) -> None:
    wire = mb.encode(frame)
    res = mb.scan_request(wire)
    assert res.frame == frame and res.consumed == len(wire)


@PROPS
@given(responses())
def test_response_round_trip(frame: mb.Frame) -> None:
    wire = mb.encode(frame)
    assert mb.scan_response(wire).frame == frame
    assert mb.scan_response(wire, slave=frame.slave, function=frame.function & 0x7F).frame == frame


@PROPS
@given(responses(), st.data())
def test_any_single_bit_flip_is_detected(frame: mb.Frame, data: st.DataObject) -> None:
    wire = bytearray(mb.encode(frame))
    bit = data.draw(st.integers(0, 8 * len(wire) - 1))
    wire[bit // 8] ^= 1 << (bit % 8)
    fc = frame.function & 0x7F
    assert FrameStream(lambda b: mb.scan_response(b, slave=frame.slave, function=fc)).feed(wire) == []


@PROPS
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_the_scanners(garbage: bytes) -> None:
    for scanner in (mb.scan_request, mb.scan_response):
        res = scanner(garbage)
        assert 0 <= res.consumed <= len(garbage)
    stream = FrameStream(lambda b: mb.scan_response(b, slave=9, function=3))
    for i in range(0, len(garbage), 5):
        stream.feed(garbage[i : i + 5])


@PROPS
@given(st.binary(max_size=120), responses(), st.binary(max_size=20))
def test_resync_finds_the_response_after_garbage(garbage: bytes, frame: mb.Frame, tail: bytes) -> None:
    fc = frame.function & 0x7F
    stream = FrameStream(lambda b: mb.scan_response(b, slave=frame.slave, function=fc))
    assert frame in stream.feed(garbage + mb.encode(frame) + tail)


@PROPS
@given(st.binary(max_size=60), requests())
def test_resync_finds_the_request_after_garbage(garbage: bytes, frame: mb.Frame) -> None:
    assert frame in FrameStream(mb.scan_request).feed(garbage + mb.encode(frame))


def test_decode_registers_rejects_wrong_count() -> None:
    with pytest.raises(ValueError, match="expected 6"):
        mb.decode_registers(mb.registers_response(9, 3, [1, 2]), 3)
