"""UR3 backend through the real ur_rtde 1.6.5 library against the UR controller emulator."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ur3_rig import HOST, Ticker, along_x, approved, await_until, opened_arm, ramp, ur3_config, wait_until

from hw import commands, errors
from hw.commands import Approved
from hw.config import CamerasConfig, DynamixelGripperConfig, HalConfig, RealSenseCameraConfig
from hw.interfaces import ServoCommand
from hw.registry import BuildContext, load_backend
from hw.types import FaultKind, SafetyMode, Waypoint
from hw.ur3.arm import UR3Arm
from hw.ur3.channels import FAULT_BITS
from hw.ur3.emulator import EmulatorProcess

pytestmark = [pytest.mark.hil, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[2]


def test_connects_through_ur_rtde_and_reports_state(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            arm = rig.arm
            assert arm.frequency_hz == 125.0  # CB3 PolyScope 3.x: ur_rtde's 125 Hz
            info = arm.info()
            assert info.firmware.startswith("3.15") and info.model == "UR3"
            s1 = await arm.read_state()
            await asyncio.sleep(0.1)
            s2 = await arm.read_state()
            assert s1.connected and s1.program_running and s1.safety_mode == SafetyMode.NORMAL
            assert s2.t_controller > s1.t_controller  # the controller clock advances
            np.testing.assert_allclose(s2.tcp_pose, [0.0, -0.30, 0.25, np.pi, 0.0, 0.0], atol=1e-9)
            stats = emu.request("stats")
            assert stats["program_starts"] == 1  # ur_rtde uploaded its control script
            assert stats["watchdog_hz"] == pytest.approx(10.0)  # setWatchdog at open
            assert rig.faults.faults == []

    asyncio.run(main())


def test_servo_stream_follows_target_within_limits(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            arm = rig.arm
            start = (await arm.read_state()).tcp_pose.copy()
            goal = start + along_x(0.15)
            emu.request("stats", clear=True)
            # a step the limits cannot follow: reach the goal 50 ms from now
            await arm.servo(approved([Waypoint(t=time.monotonic() + 0.05, pose=goal)]))
            await asyncio.sleep(0.2)
            mid = (await arm.read_state()).tcp_pose
            assert 0.005 < mid[0] - start[0] < 0.14  # moving, not jumping
            await asyncio.sleep(0.6)
            end = await arm.read_state()
            np.testing.assert_allclose(end.tcp_pose[:3], goal[:3], atol=1e-4)
            np.testing.assert_allclose(np.linalg.norm(end.tcp_speed[:3]), 0.0, atol=1e-6)
            stats = emu.request("stats")
            limits = arm.limits
            assert 0.5 * limits.max_tcp_speed < stats["max_speed"] <= limits.max_tcp_speed + 1e-9
            assert stats["max_accel"] <= limits.max_tcp_accel * (1 + 1e-6)
            assert stats["servo_count"] > 50  # servoL streamed every cycle
            assert stats["servo_params"][0] == pytest.approx(1 / 125)  # time = one cycle
            assert stats["servo_params"][1:] == pytest.approx([0.1, 300.0])  # lookahead, gain

    asyncio.run(main())


def test_protective_stop_fault_in_one_cycle_then_operator_recovery(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            arm = rig.arm
            start = (await arm.read_state()).tcp_pose.copy()
            far = start + along_x(0.20)
            await arm.servo(approved(ramp(start, far, time.monotonic(), 1.0)))
            await asyncio.sleep(0.3)
            emu.request("protective_stop")
            _, fault = await rig.faults.wait_for(FaultKind.PROTECTIVE_STOP, 1.0)
            # one cycle: the driver cycle that first read the stopped state raised the fault
            assert arm._channels is not None
            batch = arm._channels.state.last(arm._channels.state.capacity)
            first = int(np.argmax(batch["safety_mode"] == SafetyMode.PROTECTIVE_STOP))
            assert batch["safety_mode"][first] == SafetyMode.PROTECTIVE_STOP
            assert batch.t[first] == fault.t_host
            assert batch["faults"][first] & FAULT_BITS[FaultKind.PROTECTIVE_STOP]
            assert FaultKind.PROGRAM_STOPPED not in rig.faults.kinds()  # reported as the stop, not twice
            with pytest.raises(errors.ProtectiveStopError):
                await arm.servo(approved(ramp(start, far, time.monotonic(), 1.0)))
            stopped_at = (await arm.read_state()).tcp_pose.copy()
            assert 0.01 < stopped_at[0] - start[0] < 0.19  # halted mid-way

            await arm.clear_protective_stop()
            assert arm.active_faults == frozenset()
            state = await arm.read_state()
            assert state.program_running and state.safety_mode == SafetyMode.NORMAL
            emu.request("stats", clear=True)
            back = stopped_at - along_x(0.05)
            await arm.servo(approved(ramp(stopped_at, back, time.monotonic() + 0.1, 0.5)))
            await asyncio.sleep(0.9)
            stats = emu.request("stats")
            # the first servoL after the re-upload targets the measured pose: no jump toward `far`
            first_target = np.array(stats["first_servo_targets"][-1])
            np.testing.assert_allclose(first_target[:3], stopped_at[:3], atol=2e-3)
            assert stats["max_accel"] <= arm.limits.max_tcp_accel * (1 + 1e-6)
            np.testing.assert_allclose((await arm.read_state()).tcp_pose[:3], back[:3], atol=1e-4)
            assert stats["unlocks"] == 1 and stats["program_starts"] == 2

    asyncio.run(main())


def test_stalled_controller_at_connect_times_out_without_blocking_the_loop(emu: EmulatorProcess) -> None:
    emu.request("stall", on=True)

    async def attempt(frequency_hz: float) -> tuple[float, float]:
        arm = UR3Arm("arm", ur3_config(frequency_hz=frequency_hz, connect_timeout_s=1.5))
        async with Ticker() as ticker:
            t0 = time.monotonic()
            with pytest.raises(errors.HalTimeoutError):
                await arm.open()
            elapsed = time.monotonic() - t0
            await arm.close()
        return elapsed, ticker.max_gap

    async def main() -> None:
        # explicit rate: the driver's ur_rtde constructor blocks (GIL held) and is killed
        elapsed, gap = await attempt(125.0)
        assert elapsed < 1.5 + 1.0
        assert gap < 0.05
        # rate -1: the dashboard probe that picks 125/500 Hz stalls first
        elapsed, gap = await attempt(-1.0)
        assert elapsed < 1.5 + 1.0
        assert gap < 0.05

    asyncio.run(main())


def test_stall_after_connect_reports_stale(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            async with Ticker() as ticker:
                emu.request("stall", on=True)
                _, fault = await rig.faults.wait_for(FaultKind.STALE, 1.0)
                assert "timestamp" in fault.detail
                state = await rig.arm.read_state()
                assert not state.connected  # isConnected() still says True; freshness decides
                with pytest.raises(errors.HalConnectionError):
                    await rig.arm.servo(approved([Waypoint(t=time.monotonic() + 0.1, pose=state.tcp_pose)]))
            assert ticker.max_gap < 0.05
            t_close = time.monotonic()
        assert time.monotonic() - t_close < 3.0  # close does not wait on the dead controller

    asyncio.run(main())


def test_disconnect_reports_fault(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            emu.request("disconnect", refuse=True)
            _, fault = await rig.faults.wait_for(FaultKind.DISCONNECTED, 1.0)
            assert fault.device == "arm"
            assert not (await rig.arm.read_state()).connected

    asyncio.run(main())


def test_robot_watchdog_stops_the_arm_when_kicks_stop(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            arm = rig.arm
            start = (await arm.read_state()).tcp_pose.copy()
            await arm.servo(approved(ramp(start, start + along_x(0.1), time.monotonic(), 2.0)))
            await asyncio.sleep(0.3)
            assert emu.request("stats")["program_running"]
            rig.kicker.stop()  # the service hangs: no more kicks
            # the driver forwards kicks for 1/10 Hz more, the controller waits 1/10 Hz for input
            await await_until(lambda: emu.request("stats")["watchdog_trips"] == 1, 1.0, "robot watchdog trip")
            stats = emu.request("stats")
            assert not stats["program_running"]
            await rig.faults.wait_for(FaultKind.PROGRAM_STOPPED, 1.0)
            await asyncio.sleep(0.2)
            assert np.linalg.norm(emu.request("stats")["velocity"][:3]) == 0.0  # the arm came to rest

    asyncio.run(main())


def test_close_sends_servo_stop_and_stop_script(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            start = (await rig.arm.read_state()).tcp_pose.copy()
            await rig.arm.servo(approved(ramp(start, start + along_x(0.02), time.monotonic(), 0.3)))
            await asyncio.sleep(0.4)
            emu.request("stats", clear=True)

    asyncio.run(main())
    stats = emu.request("stats")
    assert stats["commands"].get("16") == 1  # servoStop
    assert stats["commands"].get("255") == 1  # stopScript
    assert not stats["program_running"]
    wait_until(lambda: not emu.request("stats")["connections"], 2.0, "every ur_rtde connection closed")


def test_unapproved_and_stale_commands_are_refused(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            pose = (await rig.arm.read_state()).tcp_pose
            raw = ServoCommand((Waypoint(t=time.monotonic() + 0.1, pose=pose),))
            with pytest.raises(errors.NotApprovedError):
                await rig.arm.servo(raw)  # type: ignore[arg-type]
            src = commands.EpochSource()
            old = Approved(raw, epoch=src.epoch, source=src, _key=commands.claim_guard_key())
            src.bump(commands.claim_guard_key())  # the guard tripped since
            with pytest.raises(errors.NotApprovedError):
                await rig.arm.servo(old)
            with pytest.raises(ValueError, match="6-number poses"):
                await rig.arm.servo(approved([Waypoint(t=time.monotonic() + 0.1, pose=np.zeros(5))]))
            await asyncio.sleep(0.1)
            assert emu.request("stats")["servo_count"] == 0  # nothing reached the controller

    asyncio.run(main())


def test_stop_brakes_to_rest_within_limits(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            arm = rig.arm
            start = (await arm.read_state()).tcp_pose.copy()
            await arm.servo(approved(ramp(start, start + along_x(0.2), time.monotonic(), 0.4)))
            await asyncio.sleep(0.25)
            moving = await arm.read_state()
            assert np.linalg.norm(moving.tcp_speed[:3]) > 0.1
            await arm.stop()
            await asyncio.sleep(0.4)
            rest = await arm.read_state()
            assert np.linalg.norm(rest.tcp_speed[:3]) < 1e-6
            assert rest.tcp_pose[0] < start[0] + 0.2 - 1e-3  # stopped short of the queued goal
            assert emu.request("stats")["max_accel"] <= arm.limits.max_tcp_accel * (1 + 1e-6)
            assert rest.program_running  # a stop keeps the control script running

    asyncio.run(main())


_SERVICE = """
import asyncio, sys, time
from hw.config import UR3ArmConfig
from hw.ur3.arm import UR3Arm

async def main():
    arm = UR3Arm("arm", UR3ArmConfig(backend="ur3", host="127.0.0.1", connect_timeout_s=8.0))
    await arm.open()
    sys.stdout.write("ready\\n")
    sys.stdout.flush()
    while True:
        await arm.kick_watchdog()
        await asyncio.sleep(0.02)

if __name__ == "__main__":
    asyncio.run(main())
"""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL])
def test_service_killed_by_signal_still_stops_the_robot(emu: EmulatorProcess, signum: int) -> None:
    proc = subprocess.Popen([sys.executable, "-c", _SERVICE], stdout=subprocess.PIPE, cwd=ROOT)
    try:
        assert proc.stdout is not None
        while (line := proc.stdout.readline()) and line.strip() != b"ready":
            pass  # structlog lines
        assert line.strip() == b"ready", "the service did not open the arm"
        assert emu.request("stats")["program_running"]
        emu.request("stats", clear=True)
        os.kill(proc.pid, signum)
        proc.wait(5.0)
        # the orphaned driver polls for its parent; a loaded machine can take seconds to schedule it
        wait_until(lambda: "255" in emu.request("stats")["commands"], 10.0, "stopScript from the orphaned driver")
        stats = emu.request("stats")
        assert stats["commands"].get("16") == 1  # servoStop came first
        assert stats["watchdog_trips"] == 0  # a clean stop, not the watchdog
        assert not stats["program_running"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        if proc.stdout is not None:
            proc.stdout.close()


def test_hung_driver_is_reported_killed_and_the_robot_watchdog_stops_the_arm(emu: EmulatorProcess) -> None:
    async def main() -> None:
        async with opened_arm() as rig:
            arm = rig.arm
            pid = int(arm.info().extra["driver_pid"])
            start = (await arm.read_state()).tcp_pose.copy()
            await arm.servo(approved(ramp(start, start + along_x(0.1), time.monotonic(), 2.0)))
            await asyncio.sleep(0.2)
            async with Ticker() as ticker:
                os.kill(pid, signal.SIGSTOP)  # the driver hangs (as if stuck in ur_rtde)
                _, fault = await rig.faults.wait_for(FaultKind.STALE, 1.0)
                assert "driver" in fault.detail
                await await_until(lambda: emu.request("stats")["watchdog_trips"] == 1, 1.0, "robot watchdog")
                t0 = time.monotonic()
                await arm.close()
                assert time.monotonic() - t0 < 2.0  # killed, not waited for
            assert ticker.max_gap < 0.05
            assert not emu.request("stats")["program_running"]

    asyncio.run(main())


def test_e_series_controller_streams_at_500_hz(emulator: EmulatorProcess) -> None:
    async def main(emu: EmulatorProcess) -> None:
        async with opened_arm() as rig:
            assert rig.arm.frequency_hz == 500.0
            assert rig.arm.info().firmware.startswith("5.")
            assert rig.arm.info().serial == "2018300001"  # PolyScope >= 5.6 has "get serial number"
            start = (await rig.arm.read_state()).tcp_pose.copy()
            emu.request("stats", clear=True)
            await rig.arm.servo(approved(ramp(start, start + along_x(0.03), time.monotonic(), 0.3)))
            await asyncio.sleep(0.5)
            stats = emu.request("stats")
            assert stats["servo_params"][0] == pytest.approx(1 / 500)
            assert stats["servo_count"] > 150
            end = (await rig.arm.read_state()).tcp_pose
            np.testing.assert_allclose(end[:3], (start + along_x(0.03))[:3], atol=1e-4)

    emulator.stop()  # free the fixed ports for an e-Series controller
    try:
        with EmulatorProcess(HOST, e_series=True) as emu:
            asyncio.run(main(emu))
    finally:
        emulator.start()


def test_config_the_library_cannot_honour_is_refused() -> None:
    with pytest.raises(errors.HalConfigError, match="30004"):
        UR3Arm("arm", ur3_config(rtde_port=30005))
    with pytest.raises(errors.HalConfigError, match="frequency_hz"):
        UR3Arm("arm", ur3_config(frequency_hz=0.0))
    real = HalConfig(
        arm=ur3_config(),
        gripper=DynamixelGripperConfig(backend="dynamixel", port="loop://"),
        cameras=CamerasConfig(**{"global": RealSenseCameraConfig(backend="realsense", serial="1"), "wrist": None}),
    )
    ctx = BuildContext(config=real, clock=_MonotonicClock(), lockstep=True)
    with pytest.raises(errors.HalConfigError, match="real time"):
        UR3Arm.from_config("arm", ur3_config(), ctx)
    ctx = BuildContext(config=real, clock=_MonotonicClock(), lockstep=False)
    assert isinstance(UR3Arm.from_config("arm", ur3_config(), ctx), UR3Arm)


class _MonotonicClock:
    def now(self) -> float:
        return time.monotonic()


def test_no_controller_is_a_connection_error(emulator: EmulatorProcess) -> None:
    emulator.stop()  # nothing listens on the UR ports now
    try:

        async def main() -> None:
            for freq in (125.0, -1.0):  # the driver's ur_rtde constructor, then the dashboard probe
                arm = UR3Arm("arm", ur3_config(frequency_hz=freq, connect_timeout_s=5.0))
                t0 = time.monotonic()
                with pytest.raises(errors.HalConnectionError, match=r"127\.0\.0\.1"):
                    await arm.open()
                await arm.close()
                assert time.monotonic() - t0 < 4.0  # refused at once, not a timeout

        asyncio.run(main())
    finally:
        emulator.start()


def test_registry_builds_the_ur3_backend() -> None:
    assert load_backend("arm", "ur3") is UR3Arm
