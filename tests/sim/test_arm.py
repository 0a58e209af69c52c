"""SimArm: waypoint following within the UR3 limits, protective stop, watchdog, approvals."""

from __future__ import annotations

import numpy as np
import pytest

from hw.errors import HalConnectionError, NotApprovedError, ProtectiveStopError
from hw.interfaces import ServoCommand
from hw.types import SafetyMode, Waypoint

from ._support import Guard, build, run


def test_far_target_is_approached_within_speed_and_accel_limits() -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            start = s0.tcp_pose.copy()
            start[0], start[2] = -0.15, 0.12
            await arm.servo(guard.servo((clock.t + 1.0, start)))
            clock.advance(1.2)
            target = start.copy()
            target[0] += 0.30
            await arm.servo(guard.servo((clock.t + 0.05, target)))  # far too soon for the limits
            speeds, xs, joints = [], [], []
            for _ in range(120):
                clock.advance(0.01)
                st = await arm.read_state()
                speeds.append(float(np.linalg.norm(st.tcp_speed[:3])))
                xs.append(st.tcp_pose[0])
                joints.append(st.joints)
            v = np.array(speeds)
            lim = arm.limits
            assert v.max() <= lim.max_tcp_speed * 1.05
            assert v.max() >= lim.max_tcp_speed * 0.9  # cruises at the limit
            assert np.abs(np.diff(v)).max() / 0.01 <= lim.max_tcp_accel * 1.3
            # a trapezoid over 0.3 m takes 0.3/1 + 1/4 = 0.55 s: not there at 0.45 s
            assert abs(xs[44] - target[0]) > 0.01
            st = await arm.read_state()
            np.testing.assert_allclose(st.tcp_pose[:3], target[:3], atol=1e-3)
            assert np.linalg.norm(st.tcp_speed[:3]) < 1e-2
            assert np.abs(np.diff(np.array(joints), axis=0)).max() < 0.1  # IK joints stay continuous
            assert st.t_controller == pytest.approx(world.time)
        finally:
            await arm.close()

    run(main())


def test_streamed_waypoints_are_followed() -> None:
    hal, _, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            t0 = clock.t
            wps = []
            for k in range(1, 11):  # 0.1 m/s down and sideways
                p = s0.tcp_pose.copy()
                p[1] += 0.01 * k
                p[2] -= 0.01 * k
                wps.append((t0 + 0.1 * k, p))
            await arm.servo(guard.servo(*wps))
            for t, p in wps:
                clock.advance(t - clock.t)
                st = await arm.read_state()
                assert np.linalg.norm(st.tcp_pose[:3] - p[:3]) < 0.004  # controller + servo lag
            clock.advance(0.3)
            st = await arm.read_state()
            np.testing.assert_allclose(st.tcp_pose[:3], wps[-1][1][:3], atol=5e-4)
        finally:
            await arm.close()

    run(main())


def test_pressing_into_the_table_latches_a_protective_stop_and_clear_reseeds() -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            target = s0.tcp_pose.copy()
            target[2] = world.config.sim.table_height - 0.10  # fingertips 10 cm into the table
            await arm.servo(guard.servo((clock.t + 1.0, target)))
            tripped_at = None
            for i in range(200):
                clock.advance(0.01)
                st = await arm.read_state()
                if st.protective_stop:
                    tripped_at = i
                    break
            assert tripped_at is not None, "no protective stop"
            assert st.safety_mode == SafetyMode.PROTECTIVE_STOP and not st.program_running
            assert st.tcp_pose[2] > target[2] + 0.05  # stopped on the table, not at the target
            with pytest.raises(ProtectiveStopError):
                await arm.servo(guard.servo((clock.t + 0.5, s0.tcp_pose)))
            clock.advance(0.5)
            held = await arm.read_state()
            assert held.protective_stop  # latched
            assert np.linalg.norm(held.tcp_force[:3]) < world.arm_ctl.cfg.protective_stop_force
            await arm.clear_protective_stop()
            cleared = await arm.read_state()
            assert cleared.safety_mode == SafetyMode.NORMAL and cleared.program_running
            clock.advance(0.5)
            after = await arm.read_state()
            # re-seeded from the measured pose: no jump toward the stale target below the table
            assert np.linalg.norm(after.tcp_pose[:3] - cleared.tcp_pose[:3]) < 0.003
            assert not after.protective_stop
            up = cleared.tcp_pose.copy()
            up[2] += 0.05
            await arm.servo(guard.servo((clock.t + 0.5, up)))
            clock.advance(0.8)
            st = await arm.read_state()
            np.testing.assert_allclose(st.tcp_pose[:3], up[:3], atol=2e-3)
        finally:
            await arm.close()

    run(main())


def test_contact_force_pushes_back_and_is_reported() -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            target = s0.tcp_pose.copy()
            target[2] = world.config.sim.table_height - 0.10
            await arm.servo(guard.servo((clock.t + 1.0, target)))
            peak = np.zeros(6)
            for _ in range(200):
                clock.advance(0.002 * 4)
                st = await arm.read_state()
                if st.tcp_force[2] > peak[2]:
                    peak = st.tcp_force
                if st.protective_stop:
                    break
            assert peak[2] > 20.0  # the table pushes the tool up
        finally:
            await arm.close()

    run(main())


def test_watchdog_not_kicked_stops_the_arm() -> None:
    hal, _, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            await arm.set_watchdog(10.0)
            for _ in range(10):
                clock.advance(0.05)
                await arm.kick_watchdog()
            s0 = await arm.read_state()
            assert s0.program_running
            target = s0.tcp_pose.copy()
            target[1] += 0.3
            await arm.servo(guard.servo((clock.t + 2.0, target)))
            for _ in range(5):  # moving, then the kicks stop
                clock.advance(0.05)
                await arm.kick_watchdog()
            clock.advance(0.12)
            st = await arm.read_state()
            assert not st.program_running
            with pytest.raises(HalConnectionError, match="watchdog"):
                await arm.servo(guard.servo((clock.t + 0.5, target)))
            clock.advance(0.5)
            a = await arm.read_state()
            clock.advance(0.2)
            b = await arm.read_state()
            assert np.linalg.norm(b.tcp_pose[:3] - a.tcp_pose[:3]) < 1e-4  # at rest, short of the target
            assert abs(b.tcp_pose[1] - target[1]) > 0.1
            await arm.clear_protective_stop()  # restarts the control script
            st = await arm.read_state()
            assert st.program_running
            await arm.kick_watchdog()
            await arm.servo(guard.servo((clock.t + 0.05, b.tcp_pose)))
        finally:
            await arm.close()

    run(main())


def test_servo_stop_decelerates_within_limits_and_drops_the_queue() -> None:
    hal, _, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            target = s0.tcp_pose.copy()
            target[0], target[2] = -0.15, 0.12
            await arm.servo(guard.servo((clock.t + 1.0, target)))
            clock.advance(1.2)
            target[0] += 0.3
            await arm.servo(guard.servo((clock.t + 0.05, target)))
            clock.advance(0.2)
            moving = await arm.read_state()
            v = float(np.linalg.norm(moving.tcp_speed[:3]))
            assert v > 0.5
            await arm.stop()
            speeds = []
            for _ in range(60):
                clock.advance(0.01)
                st = await arm.read_state()
                speeds.append(float(np.linalg.norm(st.tcp_speed[:3])))
            assert np.abs(np.diff(speeds)).max() / 0.01 <= arm.limits.max_tcp_accel * 1.3
            assert speeds[-1] < 1e-2
            braking = v * v / (2 * arm.limits.max_tcp_accel)
            travelled = st.tcp_pose[0] - moving.tcp_pose[0]
            assert travelled < braking + 0.02
            assert target[0] - st.tcp_pose[0] > 0.02  # the queued target was dropped
        finally:
            await arm.close()

    run(main())


def test_servo_refuses_unapproved_and_stale_commands() -> None:
    hal, _, clock = build()

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            raw = ServoCommand((Waypoint(clock.t + 0.1, s0.tcp_pose),))
            with pytest.raises(NotApprovedError):
                await arm.servo(raw)  # type: ignore[arg-type]
            with pytest.raises(NotApprovedError):
                await arm.servo(guard.grip(0.02))  # type: ignore[arg-type]
            stale = guard.servo((clock.t + 0.1, s0.tcp_pose))
            guard.trip()
            with pytest.raises(NotApprovedError):
                await arm.servo(stale)
            await arm.servo(guard.servo((clock.t + 0.1, s0.tcp_pose)))
        finally:
            await arm.close()

    run(main())


def test_state_latency_delays_the_reported_state() -> None:
    from ._support import hal_config

    hal, _, clock = build(hal_config(arm={"backend": "sim", "state_latency_s": 0.05}))

    async def main() -> None:
        arm, guard = hal.arm, Guard()
        await arm.open()
        try:
            s0 = await arm.read_state()
            target = s0.tcp_pose.copy()
            target[2] -= 0.1
            await arm.servo(guard.servo((clock.t + 0.5, target)))
            clock.advance(0.3)
            st = await arm.read_state()
            assert clock.t - st.t_controller == pytest.approx(0.05, abs=0.01)
            assert st.t_host == pytest.approx(clock.t)
        finally:
            await arm.close()

    run(main())
