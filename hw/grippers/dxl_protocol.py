"""DYNAMIXEL Protocol 2.0 packets: build, byte stuffing, CRC-16, scan with resynchronisation.

Wire format (little-endian)::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | [ERR] PARAM... | CRC_L CRC_H

``LEN`` counts the bytes after itself (instruction, stuffed parameters, CRC). Inside
instruction+parameters every ``FF FF FD`` is followed by an extra ``FD`` (byte stuffing), so a
header can never appear inside a packet's body. The CRC is CRC-16 with polynomial 0x8005, no
reflection, initial value 0 (what ROBOTIS calls CRC-16 IBM; catalogued as CRC-16/BUYPASS) over
every byte before it, header included.

Pure functions: no I/O here.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from hw.grippers.framing import Scan

HEADER = b"\xff\xff\xfd"
PREFIX = HEADER + b"\x00"
MIN_PACKET = 10  # header(4) id(1) len(2) inst(1) crc(2)
MAX_LENGTH_FIELD = 1024
BROADCAST_ID = 0xFE
MAX_ID = 0xFC


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REBOOT = 0x08
    SYNC_READ = 0x82
    STATUS = 0x55


ERROR_ALERT = 0x80  # hardware error: see control table "Hardware Error Status"
ERROR_NAMES = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


_TABLE = _make_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 (poly 0x8005, init 0, not reflected) as ROBOTIS defines it for Protocol 2.0."""
    table = _TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ b) & 0xFF]
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` of instruction+parameters."""
    out = bytearray()
    run = 0  # how much of FF FF FD the input ends with
    for b in body:
        out.append(b)
        if b == 0xFF:
            run = 2 if run >= 1 else 1
        elif b == 0xFD and run == 2:
            out.append(0xFD)
            run = 0
        else:
            run = 0
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes | None:
    """Undo :func:`stuff`; None when the body holds an unstuffed ``FF FF FD`` (malformed)."""
    out = bytearray()
    run = 0
    armed = False
    for b in body:
        if armed:
            armed = False
            if b != 0xFD:
                return None
            run = 0
            continue
        out.append(b)
        if b == 0xFF:
            run = 2 if run >= 1 else 1
        elif b == 0xFD and run == 2:
            armed = True
            run = 0
        else:
            run = 0
    if armed:
        return None
    return bytes(out)


@dataclass(frozen=True, slots=True)
class Packet:
    """An instruction packet, or a status packet (``instruction == STATUS``) with ``error``."""

    ident: int
    instruction: int
    params: bytes = b""
    error: int = 0

    @property
    def is_status(self) -> bool:
        return self.instruction == Instruction.STATUS

    @property
    def alert(self) -> bool:
        return bool(self.error & ERROR_ALERT)

    @property
    def error_number(self) -> int:
        return self.error & 0x7F


def encode(packet: Packet) -> bytes:
    if not 0 <= packet.ident <= BROADCAST_ID or packet.ident == 0xFD:
        raise ValueError(f"Dynamixel id {packet.ident} out of range: expected 0..252 or 254 (broadcast)")
    if not 0 <= packet.instruction <= 0xFF or not 0 <= packet.error <= 0xFF:
        raise ValueError("instruction and error must be single bytes")
    body = bytes([packet.instruction]) + (bytes([packet.error]) if packet.is_status else b"") + packet.params
    stuffed = stuff(body)
    length = len(stuffed) + 2
    if length > 0xFFFF:
        raise ValueError(f"packet too long: {length} bytes after the length field, at most 65535")
    frame = PREFIX + bytes([packet.ident, length & 0xFF, length >> 8]) + stuffed
    crc = crc16(frame)
    return frame + bytes([crc & 0xFF, crc >> 8])


def describe_error(error: int) -> str:
    parts = []
    num = error & 0x7F
    if num:
        parts.append(ERROR_NAMES.get(num, f"error {num}"))
    if error & ERROR_ALERT:
        parts.append("hardware alert")
    return ", ".join(parts) or "no error"


# ----------------------------------------------------------------------------- builders


def ping(ident: int) -> Packet:
    return Packet(ident, Instruction.PING)


def read(ident: int, address: int, length: int) -> Packet:
    return Packet(ident, Instruction.READ, address.to_bytes(2, "little") + length.to_bytes(2, "little"))


def write(ident: int, address: int, data: bytes) -> Packet:
    return Packet(ident, Instruction.WRITE, address.to_bytes(2, "little") + data)


def reboot(ident: int) -> Packet:
    return Packet(ident, Instruction.REBOOT)


def status(ident: int, error: int = 0, params: bytes = b"") -> Packet:
    return Packet(ident, Instruction.STATUS, params, error)


def status_length(n_params: int) -> int:
    """Wire length of a status packet with ``n_params`` parameter bytes (before stuffing)."""
    return 11 + n_params


# ----------------------------------------------------------------------------- scanner


def _tail_prefix(buf: bytes | bytearray) -> int:
    """How many trailing bytes could start a header (kept for the next read)."""
    n = len(buf)
    for keep in (3, 2, 1):
        if n >= keep and bytes(buf[n - keep :]) == PREFIX[:keep]:
            return keep
    return 0


def scan(buf: bytes | bytearray, *, max_length: int = MAX_LENGTH_FIELD) -> Scan[Packet]:
    """Find the first valid packet in ``buf``.

    Garbage before a header is skipped; a header whose length field is impossible
    (< 3 or > ``max_length``), whose CRC is wrong or whose body is badly stuffed is dropped and
    the scan resumes one byte later. When a plausible packet is still incomplete, later headers
    are tried too, so that a truncated packet followed by a good one does not hide it.
    """
    n = len(buf)
    pos = 0
    incomplete_at = -1
    incomplete_need = 0
    bad_before: list[int] = []
    while True:
        j = buf.find(HEADER, pos)
        if j < 0:
            break
        pos = j + 1
        if n - j < 7:
            if incomplete_at < 0:
                incomplete_at, incomplete_need = j, MIN_PACKET - (n - j)
            break
        if buf[j + 3] != 0:
            continue
        length = buf[j + 5] | (buf[j + 6] << 8)
        if length < 3 or length > max_length:
            continue
        total = 7 + length
        if n - j < total:
            if incomplete_at < 0:
                incomplete_at, incomplete_need = j, total - (n - j)
            continue
        crc = buf[j + total - 2] | (buf[j + total - 1] << 8)
        if crc16(memoryview(buf)[j : j + total - 2]) != crc:
            bad_before.append(j)
            continue
        body = unstuff(buf[j + 7 : j + total - 2])
        if body is None or not body:
            continue
        inst = body[0]
        if inst == Instruction.STATUS:
            if len(body) < 2:
                continue
            packet = Packet(buf[j + 4], inst, bytes(body[2:]), body[1])
        else:
            packet = Packet(buf[j + 4], inst, bytes(body[1:]))
        return Scan(packet, consumed=j + total, skipped=j, bad_crc=len(bad_before))
    if incomplete_at >= 0:
        cut = incomplete_at
        return Scan(
            None,
            consumed=cut,
            skipped=cut,
            bad_crc=sum(1 for b in bad_before if b < cut),
            need=max(1, incomplete_need),
            incomplete=True,
        )
    keep = _tail_prefix(buf)
    cut = n - keep
    return Scan(None, consumed=cut, skipped=cut, bad_crc=len(bad_before), need=MIN_PACKET - keep)
