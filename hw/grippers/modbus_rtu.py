"""Modbus RTU frames: build, CRC-16/MODBUS, scan requests and responses with resynchronisation.

Wire format: ``slave | function | data... | CRC_L CRC_H`` with registers big-endian and the CRC
(reflected polynomial 0xA001, initial value 0xFFFF) low byte first. RTU delimits frames by
3.5 characters of silence; a scanner here delimits them by content instead (the length implied
by the function code, then the CRC), which also works on a pty and resynchronises after garbage.

Pure functions: no I/O here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from hw.grippers.framing import Scan

READ_HOLDING = 0x03
READ_INPUT = 0x04
WRITE_SINGLE = 0x06
WRITE_MULTIPLE = 0x10
READ_WRITE_MULTIPLE = 0x17
EXCEPTION_BIT = 0x80
MIN_FRAME = 5  # an exception response: slave fc code crc crc
MAX_FRAME = 256

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server device busy",
}


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_TABLE = _make_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/MODBUS (reflected 0xA001, init 0xFFFF); sent low byte first."""
    crc = 0xFFFF
    table = _TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


@dataclass(frozen=True, slots=True)
class Frame:
    """One RTU frame; ``data`` is everything between the function code and the CRC."""

    slave: int
    function: int
    data: bytes = b""

    @property
    def is_exception(self) -> bool:
        return bool(self.function & EXCEPTION_BIT)

    @property
    def exception_code(self) -> int:
        return self.data[0] if self.is_exception and self.data else 0


def encode(frame: Frame) -> bytes:
    if not 0 <= frame.slave <= 247:
        raise ValueError(f"Modbus slave address {frame.slave} out of range: expected 0..247")
    if not 0 <= frame.function <= 0xFF:
        raise ValueError(f"Modbus function code {frame.function} is not a byte")
    body = bytes([frame.slave, frame.function]) + frame.data
    if len(body) + 2 > MAX_FRAME:
        raise ValueError(f"Modbus RTU frame of {len(body) + 2} bytes exceeds {MAX_FRAME}")
    crc = crc16(body)
    return body + bytes([crc & 0xFF, crc >> 8])


def describe_exception(code: int) -> str:
    return EXCEPTION_NAMES.get(code, f"exception {code}")


# ----------------------------------------------------------------------------- builders


def _u16(v: int) -> bytes:
    if not 0 <= v <= 0xFFFF:
        raise ValueError(f"register value {v} out of range 0..65535")
    return v.to_bytes(2, "big")


def read_registers(slave: int, address: int, count: int, *, function: int = READ_HOLDING) -> Frame:
    if function not in (READ_HOLDING, READ_INPUT):
        raise ValueError(f"function {function:#04x} does not read registers: expected 0x03 or 0x04")
    if not 1 <= count <= 125:
        raise ValueError(f"cannot read {count} registers: expected 1..125")
    return Frame(slave, function, _u16(address) + _u16(count))


def write_registers(slave: int, address: int, values: Sequence[int]) -> Frame:
    if not 1 <= len(values) <= 123:
        raise ValueError(f"cannot write {len(values)} registers: expected 1..123")
    payload = b"".join(_u16(v) for v in values)
    return Frame(slave, WRITE_MULTIPLE, _u16(address) + _u16(len(values)) + bytes([len(payload)]) + payload)


def write_register(slave: int, address: int, value: int) -> Frame:
    return Frame(slave, WRITE_SINGLE, _u16(address) + _u16(value))


def registers_response(slave: int, function: int, values: Sequence[int]) -> Frame:
    payload = b"".join(_u16(v) for v in values)
    return Frame(slave, function, bytes([len(payload)]) + payload)


def exception_response(slave: int, function: int, code: int) -> Frame:
    return Frame(slave, (function | EXCEPTION_BIT) & 0xFF, bytes([code]))


def decode_registers(frame: Frame, count: int) -> list[int]:
    """Register values of a 0x03/0x04 response; ValueError when it holds another count."""
    data = frame.data
    if not data or data[0] != len(data) - 1 or data[0] != 2 * count:
        raise ValueError(f"register response holds {len(data) - 1 if data else 0} data bytes, expected {2 * count}")
    return [int.from_bytes(data[1 + 2 * i : 3 + 2 * i], "big") for i in range(count)]


def decode_address_count(frame: Frame) -> tuple[int, int]:
    """``(address, count_or_value)`` of a read request or a 0x06/0x10 request/response."""
    if len(frame.data) < 4:
        raise ValueError(f"function {frame.function:#04x} frame too short: {len(frame.data)} data bytes")
    return int.from_bytes(frame.data[0:2], "big"), int.from_bytes(frame.data[2:4], "big")


def decode_write_values(frame: Frame) -> list[int]:
    """Register values carried by a 0x10 request."""
    data = frame.data
    if len(data) < 5 or data[4] != len(data) - 5 or data[4] % 2:
        raise ValueError("malformed write-multiple request")
    return [int.from_bytes(data[5 + 2 * i : 7 + 2 * i], "big") for i in range(data[4] // 2)]


# ----------------------------------------------------------------------------- scanners

# A length rule returns the frame's total length, 0 when more header bytes are needed, -1 to reject.
LengthRule = Callable[[bytes | bytearray, int, int], int]


def _response_length(buf: bytes | bytearray, j: int, n: int) -> int:
    fc = buf[j + 1]
    if fc & EXCEPTION_BIT:
        return 5 if (fc & 0x7F) in _KNOWN else -1
    if fc in (0x01, 0x02, READ_HOLDING, READ_INPUT, READ_WRITE_MULTIPLE):
        if n - j < 3:
            return 0
        return 5 + buf[j + 2]
    if fc in (0x05, WRITE_SINGLE, 0x0F, WRITE_MULTIPLE):
        return 8
    return -1


def _request_length(buf: bytes | bytearray, j: int, n: int) -> int:
    fc = buf[j + 1]
    if fc in (0x01, 0x02, READ_HOLDING, READ_INPUT, 0x05, WRITE_SINGLE):
        return 8
    if fc in (0x0F, WRITE_MULTIPLE):
        if n - j < 7:
            return 0
        return 9 + buf[j + 6]
    if fc == READ_WRITE_MULTIPLE:
        if n - j < 11:
            return 0
        return 13 + buf[j + 10]
    return -1


_KNOWN = frozenset({0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F, 0x10, 0x17})


def _scan(
    buf: bytes | bytearray, rule: LengthRule, slave: int | None, function: int | None, max_length: int
) -> Scan[Frame]:
    n = len(buf)
    incomplete_at = -1
    incomplete_need = 0
    bad_before: list[int] = []
    for j in range(n):
        if slave is not None and buf[j] != slave:
            continue
        if n - j < 2:
            if incomplete_at < 0:
                incomplete_at, incomplete_need = j, MIN_FRAME - (n - j)
            break
        fc = buf[j + 1]
        if function is not None and fc not in (function, function | EXCEPTION_BIT):
            continue
        total = rule(buf, j, n)
        if total < 0 or total > max_length:
            continue
        if total == 0 or n - j < total:
            if incomplete_at < 0:
                incomplete_at, incomplete_need = j, (total - (n - j)) if total else 1
            continue
        crc = buf[j + total - 2] | (buf[j + total - 1] << 8)
        if crc16(memoryview(buf)[j : j + total - 2]) != crc:
            bad_before.append(j)
            continue
        frame = Frame(buf[j], fc, bytes(buf[j + 2 : j + total - 2]))
        return Scan(frame, consumed=j + total, skipped=j, bad_crc=len(bad_before))
    if incomplete_at >= 0:
        return Scan(
            None,
            consumed=incomplete_at,
            skipped=incomplete_at,
            bad_crc=sum(1 for b in bad_before if b < incomplete_at),
            need=max(1, incomplete_need),
            incomplete=True,
        )
    return Scan(None, consumed=n, skipped=n, bad_crc=len(bad_before), need=MIN_FRAME)


def scan_response(
    buf: bytes | bytearray, *, slave: int | None = None, function: int | None = None, max_length: int = MAX_FRAME
) -> Scan[Frame]:
    """First valid response frame (optionally from ``slave`` answering ``function``)."""
    return _scan(buf, _response_length, slave, function, max_length)


def scan_request(buf: bytes | bytearray, *, slave: int | None = None, max_length: int = MAX_FRAME) -> Scan[Frame]:
    """First valid request frame (what a server sees)."""
    return _scan(buf, _request_length, slave, None, max_length)
