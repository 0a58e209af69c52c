"""DynamixelGripper through real pyserial on a pty to the X-series emulator (separate process)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hw.commands import Approved, EpochSource, claim_guard_key
from hw.config import CamerasConfig, DynamixelGripperConfig, HalConfig, RealSenseCameraConfig, UR3ArmConfig
from hw.errors import DeviceFaultError, HalTimeoutError, NotApprovedError, ProtocolError
from hw.grippers.dynamixel import (
    DynamixelGripper,
    ticks_for_width,
    velocity_units_for_speed,
    width_for_ticks,
)
from hw.grippers.emulators import EmulatorProcess
from hw.registry import BuildContext, load_backend
from hw.types import DeviceFault, FaultKind, GripperCommand, GripperFault

from .grip_support import MonotonicClock, Ticker, run, wait_for

Approve = Callable[[GripperCommand], Approved[GripperCommand]]


@pytest.fixture
def emu(dxl_emulator: EmulatorProcess) -> Iterator[EmulatorProcess]:
    dxl_emulator.clear_faults()
    dxl_emulator.call("set_hardware_error", 0)
    dxl_emulator.call("set_object", None)
    yield dxl_emulator
    dxl_emulator.clear_faults()


def config(emu: EmulatorProcess, **kw: object) -> DynamixelGripperConfig:
    return DynamixelGripperConfig.model_validate({"backend": "dynamixel", "port": emu.port, **kw})


def test_open_configures_the_servo_and_close_releases_torque(emu: EmulatorProcess, clock: MonotonicClock) -> None:
    cfg = config(emu)

    async def main() -> None:
        g = DynamixelGripper("gripper", cfg, clock)
        async with g:
            snap = emu.snapshot()
            assert snap["operating_mode"] == 5
            assert snap["current_limit"] == round(600 / 2.69)
            assert snap["torque_enable"] == 1
            assert snap["goal_position"] == round(snap["position"])  # holds where it was
            assert g.info().model == "XM430-W350"
            state = await g.read_state()
            assert state.fault == GripperFault.NONE
            assert state.width == pytest.approx(width_for_ticks(cfg, snap["position"]), abs=1e-4)
        assert emu.snapshot()["torque_enable"] == 0
        await g.close()  # idempotent

    run(main())


def test_move_reaches_the_width_with_speed_and_force_mapped(
    emu: EmulatorProcess, clock: MonotonicClock, approve: Approve
) -> None:
    cfg = config(emu)

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            await g.move(approve(GripperCommand(width=0.04, speed=0.08, force=5.0)))
            snap = emu.snapshot()
            assert snap["goal_position"] == ticks_for_width(cfg, 0.04)
            assert snap["profile_velocity"] == velocity_units_for_speed(cfg, 0.08)
            assert snap["goal_current"] == round(5.0 / cfg.newton_per_ma / 2.69)

            async def arrived() -> bool:
                s = await g.read_state()
                return abs(s.width - 0.04) < 2e-4 and not s.moving

            await wait_for(arrived, 3.0, "the fingers to reach 40 mm")

    run(main())


def test_commands_are_clamped_to_the_limits(emu: EmulatorProcess, clock: MonotonicClock, approve: Approve) -> None:
    cfg = config(emu, max_force=40.0, max_speed=0.1)

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            await g.move(approve(GripperCommand(width=0.5, speed=9.0, force=1000.0)))
            snap = emu.snapshot()
            assert snap["goal_position"] == cfg.ticks_at_width_max
            assert snap["profile_velocity"] == velocity_units_for_speed(cfg, 0.1)
            assert snap["goal_current"] == snap["current_limit"]  # 40 N = 800 mA, capped at the 600 mA limit
            await g.move(approve(GripperCommand(width=-1.0, speed=0.05, force=10.0)))
            assert emu.snapshot()["goal_position"] == cfg.ticks_at_width_min

    run(main())


def test_unapproved_and_stale_commands_are_refused(
    emu: EmulatorProcess, clock: MonotonicClock, epoch: EpochSource
) -> None:
    cfg = config(emu)

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            goal = emu.snapshot()["goal_position"]
            with pytest.raises(NotApprovedError, match="not approved"):
                await g.move(GripperCommand(width=0.02, speed=0.05, force=10.0))  # type: ignore[arg-type]
            old = Approved(GripperCommand(0.02, 0.05, 10.0), epoch=epoch.epoch, source=epoch, _key=claim_guard_key())
            epoch.bump(claim_guard_key())
            with pytest.raises(NotApprovedError, match="guard has tripped"):
                await g.move(old)
            assert emu.snapshot()["goal_position"] == goal

    run(main())


def test_object_contact_stops_the_fingers_and_force_rises(
    emu: EmulatorProcess, clock: MonotonicClock, approve: Approve
) -> None:
    cfg = config(emu)

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            await g.move(approve(GripperCommand(width=0.085, speed=0.1, force=20.0)))

            async def opened() -> bool:
                return (await g.read_state()).width > 0.084

            await wait_for(opened, 3.0, "the fingers to open")
            emu.call("set_object", ticks_for_width(cfg, 0.05))
            await g.move(approve(GripperCommand(width=0.0, speed=0.1, force=20.0)))

            async def gripping() -> bool:
                s = await g.read_state()
                return s.force > 15.0

            await wait_for(gripping, 3.0, "grip force to build up")
            state = await g.read_state()
            assert state.width == pytest.approx(0.05, abs=2e-4)
            assert state.force == pytest.approx(20.0, rel=0.05)

    run(main())


def test_hardware_error_is_a_fault_until_reboot(emu: EmulatorProcess, clock: MonotonicClock, approve: Approve) -> None:
    cfg = config(emu)
    faults: list[DeviceFault] = []

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            g.subscribe_faults(faults.append)
            reboots = emu.snapshot()["reboots"]
            emu.call("set_hardware_error", 0x20)

            async def overloaded() -> bool:
                return (await g.read_state()).fault == GripperFault.OVERLOAD

            await wait_for(overloaded, 2.0, "the overload fault")
            assert "overload" in (await g.read_state()).fault_detail
            await asyncio.sleep(0)
            assert [f.kind for f in faults if f.kind == FaultKind.HARDWARE] == [FaultKind.HARDWARE]
            with pytest.raises(DeviceFaultError, match="clear_fault"):
                await g.move(approve(GripperCommand(0.03, 0.05, 10.0)))
            await g.clear_fault()
            snap = emu.snapshot()
            assert snap["reboots"] == reboots + 1
            assert snap["hardware_error"] == 0 and snap["torque_enable"] == 1
            assert (await g.read_state()).fault == GripperFault.NONE
            await g.move(approve(GripperCommand(0.03, 0.05, 10.0)))
            assert emu.snapshot()["goal_position"] == ticks_for_width(cfg, 0.03)

    run(main())


def test_stalled_device_times_out_without_stalling_the_loop(
    emu: EmulatorProcess, clock: MonotonicClock, approve: Approve
) -> None:
    cfg = config(emu)
    faults: list[DeviceFault] = []

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            g.subscribe_faults(faults.append)
            async with Ticker() as ticker:
                emu.inject("no_reply")
                with pytest.raises(HalTimeoutError, match=r"no reply to WRITE move .* \(3 attempts at 57600 baud\)"):
                    await g.move(approve(GripperCommand(0.03, 0.05, 10.0)))
                state = await g.read_state()
                assert state.fault == GripperFault.COMMUNICATION
                assert "no status for" in state.fault_detail
                assert [f.kind for f in faults if f.kind == FaultKind.TIMEOUT] == [FaultKind.TIMEOUT]
                with pytest.raises(HalTimeoutError):
                    await g.stop()
            assert ticker.max_gap < 0.05
            emu.clear_faults()

            async def healthy() -> bool:
                return (await g.read_state()).fault == GripperFault.NONE

            await wait_for(healthy, 2.0, "fresh status after the stall")

    run(main())


def test_garbage_is_resynchronised_and_bad_crc_is_an_error(
    emu: EmulatorProcess, clock: MonotonicClock, approve: Approve
) -> None:
    cfg = config(emu)

    async def main() -> None:
        async with DynamixelGripper("gripper", cfg, clock) as g:
            emu.inject("garbage")
            for w in (0.03, 0.04, 0.05):
                await g.move(approve(GripperCommand(w, 0.05, 10.0)))
            assert g.link.stats.skipped_bytes > 0
            assert emu.snapshot()["goal_position"] == ticks_for_width(cfg, 0.05)
            emu.clear_faults()
            emu.inject("bad_crc")
            with pytest.raises(ProtocolError, match="bad CRC"):
                await g.move(approve(GripperCommand(0.06, 0.05, 10.0)))
            emu.clear_faults()

    run(main())


def test_open_fails_cleanly_when_no_servo_answers(emu: EmulatorProcess, clock: MonotonicClock) -> None:
    cfg = config(emu, servo_id=7)

    async def main() -> None:
        g = DynamixelGripper("gripper", cfg, clock)
        with pytest.raises(HalTimeoutError, match="no reply to PING id 7 at 57600 baud"):
            await g.open()
        await g.close()

    run(main())


@given(st.integers(-4096, 8192))
def test_calibration_round_trips(ticks: int) -> None:
    for lo, hi in ((2048, 1024), (100, 3000)):
        cfg = DynamixelGripperConfig(
            backend="dynamixel", port="x", ticks_at_width_min=lo, ticks_at_width_max=hi, width_min=0.01, width_max=0.09
        )
        assert ticks_for_width(cfg, width_for_ticks(cfg, ticks)) == ticks
        assert width_for_ticks(cfg, lo) == pytest.approx(0.01)
        assert width_for_ticks(cfg, hi) == pytest.approx(0.09)


def test_registry_builds_the_backend(emu: EmulatorProcess, clock: MonotonicClock) -> None:
    hal_cfg = HalConfig(
        arm=UR3ArmConfig(backend="ur3", host="127.0.0.1"),
        gripper=config(emu),
        cameras=CamerasConfig.model_validate(
            {"global": RealSenseCameraConfig(backend="realsense", serial="1"), "wrist": None}
        ),
    )
    cls = load_backend("gripper", "dynamixel")
    assert cls is DynamixelGripper
    ctx = BuildContext(config=hal_cfg, clock=clock, lockstep=False)
    g = cls.from_config("gripper", hal_cfg.gripper, ctx)
    assert isinstance(g, DynamixelGripper) and g.width_range == (0.0, 0.085)


def test_dynamixel_sdk_talks_to_the_emulator(emu: EmulatorProcess) -> None:
    sdk = pytest.importorskip("dynamixel_sdk")
    port = sdk.PortHandler(emu.port)
    assert port.openPort() and port.setBaudRate(57600)
    try:
        handler = sdk.PacketHandler(2.0)
        model, result, error = handler.ping(port, 1)
        assert (model, result, error) == (1020, sdk.COMM_SUCCESS, 0)
        result, error = handler.write1ByteTxRx(port, 1, 64, 0)
        assert (result, error) == (sdk.COMM_SUCCESS, 0)
        result, error = handler.write4ByteTxRx(port, 1, 116, 1500)
        assert (result, error) == (sdk.COMM_SUCCESS, 0)
        goal, result, error = handler.read4ByteTxRx(port, 1, 116)
        assert (goal, result, error) == (1500, sdk.COMM_SUCCESS, 0)
        _, result, error = handler.read2ByteTxRx(port, 1, 0)
        result, error = handler.write2ByteTxRx(port, 1, 0, 5)  # model number is read-only
        assert result == sdk.COMM_SUCCESS and error == 7
    finally:
        port.closePort()
