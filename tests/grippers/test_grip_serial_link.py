"""The owner-thread link through real pyserial on a pty: retries, timeouts, resync, errors."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from hw.errors import HalConnectionError, HalTimeoutError, ProtocolError
from hw.grippers import dxl_protocol as dxl
from hw.grippers.dxl_table import Addr
from hw.grippers.emulators import DynamixelEmulator, EmulatorThread
from hw.grippers.emulators.pty_port import PtyPort
from hw.grippers.serial_link import SerialLink

from .grip_support import run

TIMEOUT = 0.03
RETRIES = 2


@pytest.fixture
def emu() -> Iterator[EmulatorThread]:
    with EmulatorThread(DynamixelEmulator(1_000_000, reply_delay_s=0.0002)) as e:
        yield e


@pytest.fixture
def link(emu: EmulatorThread) -> Iterator[SerialLink]:
    lk = SerialLink("test", emu.port, 1_000_000, timeout_s=TIMEOUT, retries=RETRIES)
    lk.start()
    lk.submit(lk.open_port).result(timeout=2)
    yield lk
    lk.stop()


def ping(link: SerialLink) -> dxl.Packet:
    def job() -> dxl.Packet:
        return link.transact(
            dxl.encode(dxl.ping(1)), dxl.scan, lambda p: p.is_status and p.ident == 1, what="PING", reply_len=14
        )

    return link.submit(job).result(timeout=5)


def test_transaction_returns_the_reply(link: SerialLink) -> None:
    pong = ping(link)
    assert int.from_bytes(pong.params[:2], "little") == 1020
    assert link.stats.attempts == 1 and link.stats.retries == 0


def test_garbage_before_the_reply_is_skipped(link: SerialLink, emu: EmulatorThread) -> None:
    emu.inject("garbage", 5)
    for _ in range(5):
        assert ping(link).params[:2] == (1020).to_bytes(2, "little")
    assert link.stats.skipped_bytes > 0
    assert link.stats.retries == 0


def test_stale_bytes_between_transactions_are_drained(link: SerialLink, emu: EmulatorThread) -> None:
    emu.send_garbage(40)
    time.sleep(0.05)
    ping(link)
    assert link.stats.skipped_bytes >= 40 and link.stats.retries == 0


def test_one_bad_crc_is_retried(link: SerialLink, emu: EmulatorThread) -> None:
    emu.inject("bad_crc", 1)
    ping(link)
    assert link.stats.retries == 1 and link.stats.bad_crc == 1


def test_persistent_bad_crc_raises_protocol_error_after_bounded_retries(link: SerialLink, emu: EmulatorThread) -> None:
    before = emu.emulator.requests
    emu.inject("bad_crc")
    with pytest.raises(ProtocolError, match=r"no valid reply to PING in 3 attempts: .*bad CRC"):
        ping(link)
    assert emu.emulator.requests - before == RETRIES + 1


def test_partial_frames_raise_protocol_error(link: SerialLink, emu: EmulatorThread) -> None:
    emu.inject("partial")
    with pytest.raises(ProtocolError, match="truncated frame"):
        ping(link)
    emu.clear_faults()
    assert ping(link).is_status  # the link recovers once the device does


def test_no_reply_raises_timeout_within_the_bound(link: SerialLink, emu: EmulatorThread) -> None:
    emu.inject("no_reply")
    t0 = time.monotonic()
    with pytest.raises(HalTimeoutError, match=r"no reply to PING within 30 ms \(3 attempts at 1000000 baud\)"):
        ping(link)
    elapsed = time.monotonic() - t0
    assert (RETRIES + 1) * TIMEOUT <= elapsed < 1.0


def test_foreign_replies_are_not_taken_for_the_answer(link: SerialLink) -> None:
    def job() -> dxl.Packet:
        # expect a status from id 7: the servo (id 1) answers, the reply is skipped, nothing else comes
        return link.transact(
            dxl.encode(dxl.ping(1)), dxl.scan, lambda p: p.ident == 7, what="PING", reply_len=14, retries=0
        )

    with pytest.raises(ProtocolError, match="not answering the request"):
        link.submit(job).result(timeout=5)
    assert link.stats.foreign_frames == 1


def test_io_off_the_owner_thread_is_refused(link: SerialLink) -> None:
    with pytest.raises(RuntimeError, match="owner thread"):
        link.transact(dxl.encode(dxl.ping(1)), dxl.scan, lambda p: True, what="PING", reply_len=14)


def test_missing_port_is_a_connection_error() -> None:
    lk = SerialLink("test", "/dev/does-not-exist", 57600, timeout_s=TIMEOUT, retries=0)
    lk.start()
    with pytest.raises(HalConnectionError, match="cannot open serial port '/dev/does-not-exist'"):
        lk.submit(lk.open_port).result(timeout=5)
    lk.stop()


def test_call_deadline_keeps_the_loop_free(link: SerialLink) -> None:
    async def main() -> float:
        t0 = time.monotonic()
        with pytest.raises(HalTimeoutError, match="slow job did not complete within 50 ms"):
            await link.call(lambda: time.sleep(0.3), what="slow job", timeout=0.05)
        return time.monotonic() - t0

    assert run(main()) < 0.25


def test_stopped_link_refuses_jobs(link: SerialLink) -> None:
    run(link.aclose())
    with pytest.raises(HalConnectionError, match="not running"):
        link.submit(lambda: None).result(timeout=1)


def test_device_status_error_comes_back_as_a_valid_frame(link: SerialLink) -> None:
    def job() -> dxl.Packet:
        write = dxl.write(1, Addr.MODEL_NUMBER, b"\x00\x00")  # read-only: access error
        return link.transact(dxl.encode(write), dxl.scan, lambda p: p.is_status, what="WRITE", reply_len=11)

    reply = link.submit(job).result(timeout=5)
    assert reply.error_number == 7


def test_poll_runs_between_jobs(emu: EmulatorThread) -> None:
    polls: list[float] = []
    lk: SerialLink

    def poll() -> None:
        lk.transact(dxl.encode(dxl.ping(1)), dxl.scan, lambda p: p.is_status, what="poll", reply_len=14, retries=0)
        polls.append(time.monotonic())

    lk = SerialLink("test", emu.port, 1_000_000, timeout_s=TIMEOUT, retries=0, poll=poll, poll_period_s=0.01)
    lk.start()
    lk.submit(lk.open_port).result(timeout=2)
    lk.set_polling(True)
    time.sleep(0.3)
    run(lk.aclose())
    assert 10 <= len(polls) <= 40


def test_false_long_header_does_not_delay_a_good_reply() -> None:
    pty = PtyPort(1_000_000)
    fake = b"\xff\xff\xfd\x00\x01\x28\x00"  # a header announcing 40 more bytes that never come
    good = dxl.encode(dxl.status(1, 0, b"\x01\x02\x03"))

    def responder() -> None:
        pty.serial.timeout = 2.0
        if pty.serial.read(10):
            pty.serial.write(fake)
            time.sleep(0.02)
            pty.serial.write(good)

    thread = threading.Thread(target=responder, daemon=True)
    thread.start()
    lk = SerialLink("test", pty.path, 1_000_000, timeout_s=0.5, retries=0)
    lk.start()
    try:
        lk.submit(lk.open_port).result(timeout=2)

        def job() -> tuple[dxl.Packet, float]:
            t0 = time.monotonic()
            reply = lk.transact(dxl.encode(dxl.ping(1)), dxl.scan, lambda p: p.is_status, what="PING", reply_len=14)
            return reply, time.monotonic() - t0

        reply, elapsed = lk.submit(job).result(timeout=5)
        assert reply.params == b"\x01\x02\x03"
        assert elapsed < 0.25  # well inside the 0.5 s timeout the false header would have run into
        assert lk.stats.skipped_bytes == len(fake)
    finally:
        lk.stop()
        thread.join(timeout=2)
        pty.close()
