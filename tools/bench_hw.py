"""Hardware-backend benchmarks against the protocol emulators (prints figures; never fails on them).

    .venv/bin/python tools/bench_hw.py --only ur3 [--seconds 10] [--json out.json]

Sections (``--only``): ``ur3`` (servo stream jitter at the controller rate, protective stop and
stall -> fault callback latency, event-loop blocking), ``gripper`` (added by the gripper
backends), ``all``. Each section is a function ``bench_<name>(args) -> dict`` registered in
``SECTIONS``; it starts and stops its own emulator.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hw.commands import Approved  # noqa: E402
from hw.config import UR3ArmConfig  # noqa: E402
from hw.interfaces import Arm, Gripper, ServoCommand  # noqa: E402
from hw.types import ArmLimits, DeviceFault, FaultKind, FloatArray, GripperCommand, Waypoint  # noqa: E402
from vista_rt.config import SafetyConfig, WorkspaceConfig  # noqa: E402
from vista_rt.safety.guard import SafetyGuard  # noqa: E402

Section = Callable[[argparse.Namespace], dict[str, Any]]


# --------------------------------------------------------------------------- helpers
def percentiles(values: np.ndarray, scale: float = 1e3) -> dict[str, float]:
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    v = np.asarray(values) * scale
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(np.max(v)),
        "n": int(v.size),
    }


def interval_stats(stamps: list[float], period: float) -> dict[str, dict[str, float]]:
    """Inter-arrival intervals and their jitter ``|dt - period|``, in ms."""
    d = np.diff(np.asarray(stamps, dtype=np.float64))
    return {"interval_ms": percentiles(d), "jitter_ms": percentiles(np.abs(d - period))}


def fmt(p: dict[str, float]) -> str:
    return f"p50 {p['p50']:7.3f}  p99 {p['p99']:7.3f}  max {p['max']:7.3f}  (n={p['n']})"


class LoopGap:
    """Largest gap between 5 ms ticks of the event loop while the section runs."""

    def __init__(self) -> None:
        self.max_gap = 0.0
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(0.005)
            now = time.monotonic()
            self.max_gap = max(self.max_gap, now - last)
            last = now

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


# --------------------------------------------------------------------------- ur3
# Every benchmark command passes a real safety guard, with limits wide enough for the
# benchmark motions (the arm's own UR3 limits still apply).
_SAFETY = SafetyConfig(
    workspace=WorkspaceConfig(min=(-0.6, -0.6, -0.1), max=(0.6, 0.6, 0.8)),
    max_tcp_speed=1.0,
    max_tcp_accel=4.0,
    max_tcp_angular_speed=3.0,
    max_gripper_increment=0.2,
    max_gripper_force=300.0,
)
_GUARDS: dict[str, SafetyGuard] = {}


def _guard(gripper: Gripper | None = None) -> SafetyGuard:
    key = "gripper" if gripper is not None else "arm"
    if key not in _GUARDS:
        rng, speed, force = (
            (gripper.width_range, gripper.max_speed, gripper.max_force) if gripper else ((0.0, 0.1), 0.1, 40.0)
        )
        _GUARDS[key] = SafetyGuard(_SAFETY, ArmLimits(), rng, speed, force)
    return _GUARDS[key]


async def _approved(arm: Arm, waypoints: list[Waypoint]) -> Approved[ServoCommand]:
    verdict = _guard().approve_arm(waypoints, await arm.read_state(), time.monotonic())
    if verdict.approved is None:
        raise RuntimeError(f"the safety guard refused a benchmark command: {verdict.reject}")
    return verdict.approved


async def _ur3(args: argparse.Namespace, emu: Any) -> dict[str, Any]:
    from hw.ur3.arm import UR3Arm

    out: dict[str, Any] = {}
    arm = UR3Arm("arm", UR3ArmConfig(backend="ur3", host="127.0.0.1", connect_timeout_s=10.0))
    faults: list[tuple[float, DeviceFault]] = []
    arm.subscribe_faults(lambda f: faults.append((time.monotonic(), f)))
    gap = LoopGap()
    gap.start()
    t0 = time.monotonic()
    await arm.open()
    out["open_s"] = time.monotonic() - t0
    await gap.stop()
    out["event_loop_max_gap_open_ms"] = gap.max_gap * 1e3
    gap = LoopGap()
    gap.start()
    period = 1.0 / arm.frequency_hz
    out["frequency_hz"] = arm.frequency_hz

    async def kick() -> None:  # the runtime's watchdog tick, 20 Hz
        while True:
            await arm.kick_watchdog()
            await asyncio.sleep(0.05)

    kicker = asyncio.create_task(kick())
    try:
        center = (await arm.read_state()).tcp_pose.copy()

        def circle(t: float) -> FloatArray:
            a = 2 * np.pi * 0.2 * (t - t0)
            out: FloatArray = center + np.array([0.03 * np.sin(a), 0.03 * (1 - np.cos(a)), 0.0, 0.0, 0.0, 0.0])
            return out

        # --- servo stream: a policy-like chunk of 8 waypoints every 50 ms
        await arm.driver_stats(clear=True)
        await asyncio.to_thread(emu.request, "stats", clear=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            now = time.monotonic()
            await arm.servo(
                await _approved(arm, [Waypoint(t=now + 0.05 * i, pose=circle(now + 0.05 * i)) for i in range(1, 9)])
            )
            await asyncio.sleep(0.05)
        driver = await arm.driver_stats()
        stats = await asyncio.to_thread(emu.request, "stats", arrivals=True)
        out["servo_emulator_kernel"] = interval_stats(stats["servo_arrivals"], period)
        out["servo_emulator_user"] = interval_stats(stats["servo_arrivals_user"], period)
        out["servo_client"] = interval_stats(driver["servo_sends"], period)
        out["driver_overruns"] = driver["overruns"]
        # > 0: ProcessHost woke the cycle after the send time (the send went out late)
        out["driver_wake_after_grid_ms"] = percentiles(np.maximum(0.0, np.asarray(driver["wake_late"])))
        out["emulator_overruns"] = stats["overruns"]

        # --- protective stop -> fault callback
        inject, publish = [], []
        for _ in range(args.pstop_trials):
            faults.clear()
            now = time.monotonic()
            await arm.servo(
                await _approved(arm, [Waypoint(t=now + 0.05 * i, pose=circle(now + 0.05 * i)) for i in range(1, 9)])
            )
            await asyncio.sleep(0.2)
            t_inject = float((await asyncio.to_thread(emu.request, "protective_stop"))["t"])
            t_cb = await _wait_fault(faults, FaultKind.PROTECTIVE_STOP, 2.0)
            change = (await asyncio.to_thread(emu.request, "stats"))["safety_change"]
            sent = change.get("t_first_sent", float("nan"))
            inject.append(t_cb - t_inject)
            publish.append(t_cb - sent)
            await arm.clear_protective_stop()
        out["pstop_inject_to_callback_ms"] = percentiles(np.array(inject))
        out["pstop_first_package_to_callback_ms"] = percentiles(np.array(publish))

        # --- stalled controller -> STALE callback
        faults.clear()
        t_inject = float((await asyncio.to_thread(emu.request, "stall", on=True))["t"])
        t_cb = await _wait_fault(faults, FaultKind.STALE, 2.0)
        out["stall_inject_to_stale_callback_ms"] = (t_cb - t_inject) * 1e3
        out["state_stale_s"] = arm.cfg.state_stale_s
    finally:
        kicker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await kicker
        await gap.stop()
        out["event_loop_max_gap_ms"] = gap.max_gap * 1e3
        t0 = time.monotonic()
        await arm.close()
        out["close_s"] = time.monotonic() - t0
    return out


async def _wait_fault(faults: list[tuple[float, DeviceFault]], kind: FaultKind, timeout: float) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for t, f in faults:
            if f.kind == kind:
                return t
        await asyncio.sleep(0.001)
    raise TimeoutError(f"no {kind.value} fault within {timeout} s")


def bench_ur3(args: argparse.Namespace) -> dict[str, Any]:
    from hw.ur3.emulator import EmulatorProcess

    with EmulatorProcess("127.0.0.1", e_series=args.e_series, unlock_delay_s=0.0) as emu:
        res = asyncio.run(_ur3(args, emu))
    print(f"\n== ur3 (ur_rtde 1.6.5 against the emulator, {res['frequency_hz']:.0f} Hz, {args.seconds:.0f} s stream)")
    print(f"open {res['open_s']:.2f} s   close {res['close_s']:.2f} s")
    for key, label in (
        ("servo_emulator_kernel", "emulator, kernel rx timestamps"),
        ("servo_emulator_user", "emulator, reader thread clock "),
        ("servo_client", "client, before each servoL     "),
    ):
        print(f"servo jitter |dt-T| ms  {label}: {fmt(res[key]['jitter_ms'])}")
    print(f"servo interval ms       emulator, kernel rx timestamps: {fmt(res['servo_emulator_kernel']['interval_ms'])}")
    print(f"driver woke after its send time, ms:             {fmt(res['driver_wake_after_grid_ms'])}")
    print(f"skipped cycles: driver {res['driver_overruns']}, emulator {res['emulator_overruns']}")
    print(f"protective stop -> callback ms, from injection:     {fmt(res['pstop_inject_to_callback_ms'])}")
    print(f"protective stop -> callback ms, from 1st package:   {fmt(res['pstop_first_package_to_callback_ms'])}")
    print(
        f"stall -> STALE callback: {res['stall_inject_to_stale_callback_ms']:.1f} ms "
        f"(state_stale_s = {res['state_stale_s'] * 1e3:.0f} ms)"
    )
    print(
        f"event loop max gap (5 ms ticker): streaming + faults {res['event_loop_max_gap_ms']:.1f} ms, "
        f"open {res['event_loop_max_gap_open_ms']:.1f} ms (spawning the driver process)"
    )
    return res


# --------------------------------------------------------------------------- gripper
async def _gripper_command(gripper: Gripper, width: float) -> Approved[GripperCommand]:
    state = await gripper.read_state()
    verdict = _guard(gripper).approve_gripper(width, state, 0.0, speed=0.05, force=10.0)
    if verdict.approved is None:
        raise RuntimeError(f"the safety guard refused a benchmark command: {verdict.reject}")
    return verdict.approved


async def _gripper(args: argparse.Namespace, gripper: Any, emu: Any) -> dict[str, Any]:
    from hw.errors import HalTimeoutError
    from hw.types import GripperFault

    out: dict[str, Any] = {}
    faults: list[tuple[float, DeviceFault]] = []
    gripper.subscribe_faults(lambda f: faults.append((time.monotonic(), f)))
    lo, hi = gripper.width_range
    rng = np.random.default_rng(0)
    async with gripper:
        link = gripper.link
        out.update(baudrate=link.baudrate, timeout_s=link.timeout_s, retries=link.retries)
        out["poll_hz"] = 1.0 / link.poll_period_s
        # --- command -> status round trip: one acknowledged write, at ~50 Hz with random phase
        rtt = []
        for i in range(args.gripper_moves):
            t0 = time.perf_counter()
            await gripper.move(await _gripper_command(gripper, lo + (hi - lo) * (0.3 + 0.4 * (i % 2))))
            rtt.append(time.perf_counter() - t0)
            await asyncio.sleep(0.02 * rng.uniform(0.5, 1.5))
        out["rtt_ms"] = percentiles(np.array(rtt))
        st = link.stats
        out["rtt_link_errors"] = {"retries": st.retries, "timeouts": st.timeouts, "protocol_errors": st.protocol_errors}
        # --- stalled device (no reply) -> HalTimeoutError, with the loop's largest gap
        gap = LoopGap()
        gap.start()
        to_timeout = []
        for _ in range(args.gripper_stalls):
            await asyncio.sleep(0.3)  # fresh status before each stall
            await asyncio.to_thread(emu.inject, "no_reply")
            t_stall = time.monotonic()
            try:
                await gripper.move(await _gripper_command(gripper, 0.5 * (lo + hi)))
            except HalTimeoutError:
                to_timeout.append(time.monotonic() - t_stall)
            await asyncio.to_thread(emu.clear_faults)
        await asyncio.sleep(0.3)
        faults.clear()
        await asyncio.to_thread(emu.inject, "no_reply")
        t_stall = time.monotonic()
        while (await gripper.read_state()).fault != GripperFault.COMMUNICATION:  # noqa: ASYNC110 - the measurement
            await asyncio.sleep(0.001)
        out["stall_to_state_fault_ms"] = (time.monotonic() - t_stall) * 1e3
        out["stall_to_timeout_push_ms"] = (await _wait_fault(faults, FaultKind.TIMEOUT, 2.0) - t_stall) * 1e3
        await asyncio.to_thread(emu.clear_faults)
        await gap.stop()
        out["stall_to_timeout_error_ms"] = percentiles(np.array(to_timeout))
        out["event_loop_max_gap_ms"] = gap.max_gap * 1e3
    return out


def bench_gripper(args: argparse.Namespace) -> dict[str, Any]:
    """Dynamixel (Protocol 2.0) and Robotiq (Modbus RTU) backends through real pyserial on a pty
    to their emulators (separate processes, throttled to the configured baud)."""
    import logging

    import structlog

    from hw.config import DynamixelGripperConfig, RobotiqGripperConfig
    from hw.grippers.dynamixel import DynamixelGripper
    from hw.grippers.emulators import DynamixelEmulator, RobotiqEmulator
    from hw.grippers.emulators import EmulatorProcess as GripperEmulator
    from hw.grippers.robotiq import RobotiqGripper

    class _Clock:
        def now(self) -> float:
            return time.monotonic()

    saved = structlog.get_config()
    # the stalls are deliberate: keep the backends' expected warnings out of the figures
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    res: dict[str, Any] = {}
    try:
        with GripperEmulator(DynamixelEmulator, baudrate=57600) as emu:
            dxl_cfg = DynamixelGripperConfig(backend="dynamixel", port=emu.port)
            res["dynamixel"] = asyncio.run(_gripper(args, DynamixelGripper("gripper", dxl_cfg, _Clock()), emu))
        with GripperEmulator(RobotiqEmulator, baudrate=115200) as emu:
            rq_cfg = RobotiqGripperConfig(backend="robotiq", port=emu.port)
            res["robotiq"] = asyncio.run(_gripper(args, RobotiqGripper("gripper", rq_cfg, _Clock()), emu))
    finally:
        structlog.configure(**saved)
    print("\n== gripper (real pyserial on a pty to the emulators, throttled to baud)")
    for name, r in res.items():
        errs = ", ".join(f"{k} {v}" for k, v in r["rtt_link_errors"].items())
        print(
            f"{name}: {r['baudrate']} baud, poll {r['poll_hz']:.0f} Hz, timeout {r['timeout_s'] * 1e3:.0f} ms, "
            f"{r['retries']} retries"
        )
        print(f"  command -> status round trip ms: {fmt(r['rtt_ms'])}  [{errs}]")
        print(f"  stall -> HalTimeoutError ms:     {fmt(r['stall_to_timeout_error_ms'])}")
        print(
            f"  stall -> state COMMUNICATION {r['stall_to_state_fault_ms']:.0f} ms, "
            f"-> TIMEOUT fault push {r['stall_to_timeout_push_ms']:.0f} ms, "
            f"event loop max gap {r['event_loop_max_gap_ms']:.1f} ms"
        )
    return res


SECTIONS: dict[str, Section] = {"ur3": bench_ur3, "gripper": bench_gripper}
KNOWN = ("ur3", "gripper")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Benchmarks of the hardware backends against their emulators.")
    p.add_argument("--only", choices=[*KNOWN, "all"], default="all")
    p.add_argument("--seconds", type=float, default=10.0, help="ur3: length of the servo stream")
    p.add_argument("--pstop-trials", type=int, default=10, help="ur3: protective stops to time")
    p.add_argument("--e-series", action="store_true", help="ur3: emulate an e-Series (500 Hz) controller")
    p.add_argument("--gripper-moves", type=int, default=300, help="gripper: move commands timed per protocol")
    p.add_argument("--gripper-stalls", type=int, default=5, help="gripper: stalls timed per protocol")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = p.parse_args(argv)
    names = [n for n in KNOWN if n in SECTIONS] if args.only == "all" else [args.only]
    missing = [n for n in names if n not in SECTIONS]
    if missing:
        print(f"error: no benchmark section {missing[0]!r} in this checkout; have {sorted(SECTIONS)}", file=sys.stderr)
        return 2
    results = {name: SECTIONS[name](args) for name in names}
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
