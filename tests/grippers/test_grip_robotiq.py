"""RobotiqGripper through real pyserial on a pty to the 2F-85/140 emulator (separate process)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator

import pytest

from hw.commands import Approved
from hw.config import RobotiqGripperConfig
from hw.errors import DeviceFaultError, HalConfigError, HalTimeoutError, NotApprovedError, ProtocolError
from hw.grippers import robotiq_map as rq
from hw.grippers.emulators import EmulatorProcess, RobotiqEmulator
from hw.grippers.robotiq import RobotiqGripper
from hw.types import DeviceFault, FaultKind, GripperCommand, GripperFault

from .grip_support import MonotonicClock, Ticker, run, wait_for

Approve = Callable[[GripperCommand], Approved[GripperCommand]]


@pytest.fixture
def emu(robotiq_emulator: EmulatorProcess) -> Iterator[EmulatorProcess]:
    robotiq_emulator.clear_faults()
    robotiq_emulator.call("set_fault", 0)
    robotiq_emulator.call("set_object", None)
    yield robotiq_emulator
    robotiq_emulator.clear_faults()


def config(port: str, **kw: object) -> RobotiqGripperConfig:
    return RobotiqGripperConfig.model_validate({"backend": "robotiq", "port": port, **kw})


def test_activation_runs_once_and_close_leaves_the_fingers(clock: MonotonicClock, approve: Approve) -> None:
    with EmulatorProcess(RobotiqEmulator, baudrate=115200, activation_s=0.2) as emu:
        cfg = config(emu.port)

        async def main() -> None:
            async with RobotiqGripper("gripper", cfg, clock) as g:
                snap = emu.snapshot()
                assert snap["activations"] == 1 and snap["sta"] == rq.Sta.ACTIVE
                await g.move(approve(GripperCommand(width=0.03, speed=0.15, force=100.0)))

                async def arrived() -> bool:
                    s = await g.read_state()
                    return abs(s.width - 0.03) < 0.0005 and not s.moving

                await wait_for(arrived, 3.0, "the fingers to reach 30 mm")
            after_close = emu.snapshot()
            assert after_close["gto"] and after_close["request"].position == rq.position_for_width(0.03, 0.085)
            await asyncio.sleep(0.1)
            assert emu.snapshot()["position"] >= after_close["position"] - 0.5  # nothing opened the fingers
            async with RobotiqGripper("gripper", cfg, clock):
                assert emu.snapshot()["activations"] == 1  # already active: not re-activated

        run(main())


def test_move_maps_width_speed_and_force(emu: EmulatorProcess, clock: MonotonicClock, approve: Approve) -> None:
    cfg = config(emu.port, max_force=200.0, max_speed=0.15)

    async def main() -> None:
        async with RobotiqGripper("gripper", cfg, clock) as g:
            await g.move(approve(GripperCommand(width=0.0425, speed=0.085, force=127.5)))
            req = emu.snapshot()["request"]
            assert req.act and req.gto
            assert req.position == 128  # half the 85 mm stroke
            assert req.speed == rq.to_byte(0.085, 0.020, 0.150) == 128
            assert req.force == rq.to_byte(127.5, 20.0, 235.0) == 128
            await g.move(approve(GripperCommand(width=1.0, speed=5.0, force=5000.0)))
            req = emu.snapshot()["request"]
            assert (req.position, req.speed, req.force) == (0, 255, rq.to_byte(200.0, 20.0, 235.0))
            await g.stop()
            assert not emu.snapshot()["request"].gto

    run(main())


def test_unapproved_command_is_refused(emu: EmulatorProcess, clock: MonotonicClock) -> None:
    async def main() -> None:
        async with RobotiqGripper("gripper", config(emu.port), clock) as g:
            before = emu.snapshot()["request"]
            with pytest.raises(NotApprovedError):
                await g.move(GripperCommand(0.01, 0.05, 50.0))  # type: ignore[arg-type]
            assert emu.snapshot()["request"] == before

    run(main())


def test_object_detection(emu: EmulatorProcess, clock: MonotonicClock, approve: Approve) -> None:
    async def main() -> None:
        async with RobotiqGripper("gripper", config(emu.port), clock) as g:
            await g.move(approve(GripperCommand(width=0.085, speed=0.15, force=40.0)))
            await wait_for(lambda: _width_above(g, 0.084), 3.0, "the fingers to open")
            emu.call("set_object", rq.position_for_width(0.05, 0.085))
            await g.move(approve(GripperCommand(width=0.0, speed=0.15, force=40.0)))

            async def contact() -> bool:
                return (await g.read_state()).force > 0

            await wait_for(contact, 3.0, "contact (gOBJ=2)")
            state = await g.read_state()
            assert state.width == pytest.approx(0.05, abs=0.0005)
            assert state.force == pytest.approx(40.0, abs=1.0)
            assert not state.moving
            assert emu.snapshot()["obj"] == rq.Obj.CONTACT_CLOSING

    run(main())


async def _width_above(g: RobotiqGripper, w: float) -> bool:
    return (await g.read_state()).width > w


def test_fault_code_is_reported_and_clear_fault_reactivates(
    emu: EmulatorProcess, clock: MonotonicClock, approve: Approve
) -> None:
    faults: list[DeviceFault] = []

    async def main() -> None:
        async with RobotiqGripper("gripper", config(emu.port), clock) as g:
            g.subscribe_faults(faults.append)
            activations = emu.snapshot()["activations"]
            emu.call("set_fault", 0x0E)

            async def overcurrent() -> bool:
                return (await g.read_state()).fault == GripperFault.OVERLOAD

            await wait_for(overcurrent, 2.0, "the overcurrent fault")
            assert "overcurrent" in (await g.read_state()).fault_detail
            await asyncio.sleep(0)
            assert [f.kind for f in faults if f.kind == FaultKind.HARDWARE] == [FaultKind.HARDWARE]
            with pytest.raises(DeviceFaultError, match="clear_fault"):
                await g.move(approve(GripperCommand(0.02, 0.05, 50.0)))
            await g.clear_fault()
            snap = emu.snapshot()
            assert snap["activations"] == activations + 1 and snap["flt"] == 0
            assert (await g.read_state()).fault == GripperFault.NONE
            await g.move(approve(GripperCommand(0.02, 0.05, 50.0)))

    run(main())


def test_stalled_gripper_times_out_without_stalling_the_loop(
    emu: EmulatorProcess, clock: MonotonicClock, approve: Approve
) -> None:
    faults: list[DeviceFault] = []

    async def main() -> None:
        async with RobotiqGripper("gripper", config(emu.port), clock) as g:
            g.subscribe_faults(faults.append)
            async with Ticker() as ticker:
                emu.inject("no_reply")
                with pytest.raises(HalTimeoutError, match=r"no reply to WRITE move .* \(3 attempts at 115200 baud\)"):
                    await g.move(approve(GripperCommand(0.03, 0.05, 50.0)))
                assert (await g.read_state()).fault == GripperFault.COMMUNICATION
                assert [f.kind for f in faults if f.kind == FaultKind.TIMEOUT] == [FaultKind.TIMEOUT]
            assert ticker.max_gap < 0.05
            emu.clear_faults()
            await wait_for(lambda: _healthy(g), 2.0, "fresh status after the stall")

    run(main())


async def _healthy(g: RobotiqGripper) -> bool:
    return (await g.read_state()).fault == GripperFault.NONE


def test_partial_frames_and_garbage(emu: EmulatorProcess, clock: MonotonicClock, approve: Approve) -> None:
    async def main() -> None:
        async with RobotiqGripper("gripper", config(emu.port), clock) as g:
            emu.inject("garbage")
            for w in (0.02, 0.03):
                await g.move(approve(GripperCommand(w, 0.05, 50.0)))
            assert g.link.stats.skipped_bytes > 0
            emu.clear_faults()
            emu.inject("partial", 1)
            await g.move(approve(GripperCommand(0.04, 0.05, 50.0)))  # one truncated reply: retried
            assert g.link.stats.protocol_errors >= 1
            emu.inject("partial")
            with pytest.raises(ProtocolError, match="truncated frame"):
                await g.move(approve(GripperCommand(0.05, 0.05, 50.0)))
            emu.clear_faults()

    run(main())


def test_width_beyond_the_stroke_is_a_config_error(clock: MonotonicClock) -> None:
    with pytest.raises(HalConfigError, match="exceeds the 2f-85 stroke"):
        RobotiqGripper("gripper", config("/dev/null", width_max=0.14), clock)
    g = RobotiqGripper("gripper", config("/dev/null", model="2f-140", width_max=0.14), clock)
    assert g.width_range == (0.0, 0.14) and g.max_force == 40.0


def test_minimalmodbus_talks_to_the_emulator(emu: EmulatorProcess) -> None:
    minimalmodbus = pytest.importorskip("minimalmodbus")
    inst = minimalmodbus.Instrument(emu.port, rq.DEFAULT_SLAVE)
    inst.serial.baudrate = 115200
    inst.serial.timeout = 0.2
    try:
        inst.write_registers(rq.OUTPUT_BASE, [0x0100, 0x0000, 0x0000])  # rACT=1
        status = rq.Status.from_registers(inst.read_registers(rq.INPUT_BASE, 3, functioncode=4))
        assert status.act
        assert inst.read_registers(rq.OUTPUT_BASE, 3, functioncode=3) == [0x0100, 0, 0]
        with pytest.raises(minimalmodbus.IllegalRequestError):
            inst.read_registers(0x0100, 1, functioncode=3)
    finally:
        inst.serial.close()
