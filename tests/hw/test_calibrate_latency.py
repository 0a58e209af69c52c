"""tools/calibrate_latency.py against the simulated HAL with injected delays, the UR3 and Dynamixel
emulators (real ur_rtde and pyserial) with a RealSense recording, and a RealSense software device.

Tolerances (sim, lockstep, so the runs are deterministic):
* ``arm_state`` = the injected ``state_latency_s`` to within one controller period (8 ms): the
  simulated controller keeps its state history at its 125 Hz ticks;
* the injected gripper ``command_latency_s`` shows up in ``gripper_command`` to within 3 ms, and
  an arm state delay does not leak into ``arm_command`` (within 2 ms);
* the sim cameras render at capture time, so both capture offsets are 0 to within 12 ms (a
  quarter of the 50 ms frame period).
"""

from __future__ import annotations

import asyncio
import functools
import os
import re
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from hw.config import HalConfig
from hw.types import RGBDFrame
from tests.tools_loader import load_tool
from vista_rt.latency import LatencyCalibration, load_latency

os.environ.setdefault("MUJOCO_GL", "egl")
CONTROL_PERIOD_S = 0.008


tool = load_tool("calibrate_latency.py", "calibrate_latency_tool")


def run_tool(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = tool.main(list(args))
    out, err = capsys.readouterr()
    return int(code), out, err


# --------------------------------------------------------------------------- the injected sim delays


def test_sim_gripper_command_latency_delays_the_motion() -> None:
    from hw.commands import Approved, EpochSource, claim_guard_key
    from hw.registry import BuildContext, build_hal
    from hw.types import GripperCommand

    class StepClock:
        t = 0.0

        def now(self) -> float:
            return self.t

    clock = StepClock()
    cfg = HalConfig.model_validate(
        {"gripper": {"backend": "sim", "command_latency_s": 0.05}, "cameras": {"wrist": None}}
    )
    ctx = BuildContext(config=cfg, clock=clock, lockstep=True, seed=0)
    hal = build_hal(ctx)
    world = ctx.shared["sim_world"]
    src = EpochSource()

    def advance(dt: float) -> None:
        clock.t += dt
        world.step_until(clock.t)

    async def main() -> list[float]:
        g = hal.gripper
        await g.open()
        try:
            w0 = (await g.read_state()).width
            cmd = GripperCommand(width=w0 - 0.004, speed=0.05, force=10.0)
            await g.move(Approved(cmd, epoch=src.epoch, source=src, _key=claim_guard_key()))
            widths = []
            for _ in range(3):
                advance(0.04)
                widths.append(w0 - (await g.read_state()).width)
            await g.stop()
            return widths
        finally:
            await g.close()
            world.close()

    moved = asyncio.run(main())
    assert moved[0] < 1e-5  # 40 ms after the command: still waiting out the 50 ms latency
    assert moved[1] > 2e-4  # 80 ms: moving
    assert moved[2] > moved[1]


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, tuple[int, LatencyCalibration, str]]]:
    """The tool on the default (lockstep) sim HAL, without and with injected delays."""
    out: dict[str, tuple[int, LatencyCalibration, str]] = {}
    d = tmp_path_factory.mktemp("latency")
    runs = {
        "plain": [],
        "delayed": ["--set", "hal.arm.state_latency_s=0.03", "--set", "hal.gripper.command_latency_s=0.05"],
    }
    for name, extra in runs.items():
        path = d / f"{name}.yaml"
        cap = _Capture()
        with cap:
            code = tool.main(["--trials", "2", "--out", str(path), *extra])
        out[name] = (int(code), load_latency(path), cap.out)
    yield out


class _Capture:
    """stdout of one tool run (module-scoped fixtures cannot use capsys)."""

    def __enter__(self) -> _Capture:
        import io

        self._old = sys.stdout
        self._buf = io.StringIO()
        sys.stdout = self._buf
        return self

    def __exit__(self, *exc: object) -> None:
        sys.stdout = self._old
        self.out = self._buf.getvalue()


def test_tool_measures_the_sim_and_prints_a_table(sim_runs: dict[str, tuple[int, LatencyCalibration, str]]) -> None:
    code, cal, out = sim_runs["plain"]
    assert code == 0
    assert set(cal.entries()) == {
        "camera.global",
        "camera.wrist",
        "arm_state",
        "arm_command",
        "gripper_state",
        "gripper_command",
    }
    for line in ("camera.wrist", "arm_command", "gripper_command", "p50 ms", "p99 ms", "spread ms"):
        assert line in out
    assert cal.time_mode == "lockstep"
    assert cal.mismatches(HalConfig()) == []
    assert cal.arm_state is not None and abs(cal.arm_state.latency_s) < 1e-6  # same clock, no delay
    assert cal.arm_command is not None and 0.0 < cal.arm_command.latency_s < 0.03
    assert cal.gripper_command is not None and cal.gripper_command.samples == 2
    for role in ("wrist", "global"):
        e = cal.cameras[role]
        assert e.method.startswith("image-motion onset"), e.method
        assert abs(e.latency_s) <= 0.012, (role, e.latency_s)


def test_tool_recovers_the_injected_delays(sim_runs: dict[str, tuple[int, LatencyCalibration, str]]) -> None:
    _, plain, _ = sim_runs["plain"]
    code, delayed, _ = sim_runs["delayed"]
    assert code == 0
    assert delayed.arm_state is not None and plain.arm_command is not None and delayed.arm_command is not None
    assert 0.03 - 1e-6 <= delayed.arm_state.latency_s <= 0.03 + CONTROL_PERIOD_S
    # the state delay is measured as such and not mistaken for a slower command path
    assert delayed.arm_command.latency_s == pytest.approx(plain.arm_command.latency_s, abs=0.002)
    assert plain.gripper_command is not None and delayed.gripper_command is not None
    added = delayed.gripper_command.latency_s - plain.gripper_command.latency_s
    assert added == pytest.approx(0.05, abs=0.003)


# --------------------------------------------------------------------------- errors


def test_bad_calibration_file_config_and_output_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("arm_command: {latency_s: oops}\n")
    code, _, err = run_tool(capsys, "--show", str(bad))
    assert code == 2
    assert err.count("\n") == 1 and err.startswith(f"calibrate_latency: error: latency file {bad}: arm_command")
    code, _, err = run_tool(capsys, "--set", "runtime.rate_hz=-5", "--out", str(tmp_path / "x.yaml"))
    assert code == 2 and "runtime.rate_hz: got -5" in err and err.count("\n") == 1
    code, _, err = run_tool(capsys, "--out", str(tmp_path / "missing" / "x.yaml"))
    assert code == 2 and "does not exist" in err and err.count("\n") == 1
    code, _, err = run_tool(capsys, "--trials", "0")
    assert code == 2 and "expected an integer >= 1" in err


def test_show_prints_a_written_file(
    sim_runs: dict[str, tuple[int, LatencyCalibration, str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from vista_rt.latency import save_latency

    path = tmp_path / "l.yaml"
    save_latency(path, sim_runs["plain"][1])
    code, out, _ = run_tool(capsys, "--show", str(path))
    assert code == 0 and "gripper_command" in out and "image-motion onset" in out


# --------------------------------------------------------------------------- image motion


def _frame(img: np.ndarray) -> RGBDFrame:
    color = np.repeat(img[..., None], 3, axis=2).clip(0, 255).astype(np.uint8)
    return RGBDFrame(seq=0, t_host=0.0, t_device=0.0, color=color, depth=np.zeros(img.shape, np.float32), serial="")


def _blob(shift: float, h: int = 120, w: int = 160) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    out: np.ndarray = 60.0 + 150.0 * np.exp(-(((xx - 50.0 - shift) / 6.0) ** 2 + ((yy - 40.0) / 8.0) ** 2))
    return out


def test_motion_tracker_is_linear_in_the_displacement_and_ignores_exposure() -> None:
    tracker = tool.MotionTracker()
    cums = [tracker.update(_frame(_blob(0.7 * k))) for k in range(8)]
    signal = tool.motion_signal(np.stack(cums))
    steps = np.diff(signal)
    assert np.all(steps > 0)
    assert np.max(steps) - np.min(steps) < 0.2 * np.mean(steps)  # ~ constant per equal step
    still = tool.MotionTracker()
    cums = [still.update(_frame(_blob(0.0) + 3.0 * k)) for k in range(8)]  # brighter each frame
    assert np.max(np.abs(np.stack(cums))) < 0.05


# --------------------------------------------------------------------------- emulators


@pytest.mark.hil
@pytest.mark.slow
def test_tool_against_the_ur3_and_dynamixel_emulators(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rtde_control")
    pytest.importorskip("pyrealsense2")
    pytest.importorskip("serial")
    from hw.grippers.emulators import DynamixelEmulator, EmulatorProcess
    from hw.realsense.softdev import SyntheticScene, record_bag
    from hw.ur3.emulator import EmulatorProcess as UREmulator

    # 8 s of frames, played once in real time: the tool may start reading a few seconds late on a
    # loaded machine (1.5 s of frames left it a single frame there)
    bag = record_bag(tmp_path / "global.bag", SyntheticScene(width=320, height=240), 240)
    with (
        UREmulator("127.0.0.1", unlock_delay_s=0.0) as _ur,
        EmulatorProcess(DynamixelEmulator, baudrate=57600, start_ticks=1024) as dxl,
    ):
        # watchdog and staleness limits loose enough for a loaded 2-core CI machine
        cfg = {
            "runtime": {"time_mode": "realtime", "watchdog": {"arm_watchdog_hz": 2.0}},
            "hal": {
                "arm": {
                    "backend": "ur3",
                    "host": "127.0.0.1",
                    "connect_timeout_s": 8.0,
                    "watchdog_min_frequency_hz": 2.0,
                    "state_stale_s": 0.2,
                },
                "gripper": {"backend": "dynamixel", "port": dxl.port, "timeout_s": 0.2},
                "cameras": {
                    "global": {"backend": "realsense", "playback": str(bag), "width": 320, "height": 240, "fps": 30},
                    "wrist": None,
                },
            },
        }
        cfg_path = tmp_path / "bench.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg))
        out = tmp_path / "latency.yaml"
        t0 = time.monotonic()
        code, table, err = run_tool(capsys, "--config", str(cfg_path), "--trials", "3", "--yes", "--out", str(out))
    assert code == 0, err
    cal = load_latency(out)
    print(table, f"({time.monotonic() - t0:.1f} s)")
    assert cal.arm_command is not None and cal.arm_command.backend == "ur3" and cal.arm_command.samples >= 2
    assert 0.0 < cal.arm_command.latency_s < 0.05  # a few 8 ms controller cycles
    assert cal.arm_state is not None and 0.0 <= cal.arm_state.latency_s < 0.01
    assert "lower envelope" in cal.arm_state.method
    assert cal.gripper_command is not None and cal.gripper_command.backend == "dynamixel"
    assert 0.0 < cal.gripper_command.latency_s < 0.06
    assert cal.gripper_state is not None and cal.gripper_state.latency_s >= 0.0
    # a recording shows no motion: its offset comes from the frame timestamps
    cam = cal.cameras["global"]
    assert cam.backend == "realsense" and "clock" in cam.method and cam.samples >= 10
    assert any(n.startswith("camera.global: image motion seen in 0 of 3") for n in cal.notes)


@pytest.mark.slow
def test_software_device_on_the_host_clock_gives_its_capture_offset() -> None:
    pytest.importorskip("pyrealsense2")
    from hw.config import RealSenseCameraConfig
    from hw.realsense.camera import RealSenseCamera
    from hw.realsense.softdev import SyntheticScene, software_driver

    scene = SyntheticScene(width=320, height=240, host_clock=True)
    cfg = RealSenseCameraConfig(backend="realsense", serial=scene.serial, width=320, height=240, fps=30)
    cam = RealSenseCamera("global", cfg, driver_factory=functools.partial(software_driver, scene=scene))

    async def main() -> tuple[np.ndarray, np.ndarray, str]:
        async with cam:
            frames = [await cam.read(timeout=2.0) for _ in range(15)]
            status = await cam.status()
        return (
            np.array([f.t_host for f in frames]),
            np.array([f.t_device for f in frames]),
            str(status["timestamp_domain"]),
        )

    t_host, t_dev, domain = asyncio.run(main())
    assert domain == "global_time"
    values, method = tool.timestamp_offsets(t_host, t_dev, domain)
    assert "global time" in method
    assert np.all(values >= -1e-4) and float(np.median(values)) < 0.02  # exposure -> host, on one clock
    jitter, how = tool.timestamp_offsets(t_host, t_dev + 123.0, "hardware_clock")
    assert re.search("only jitter", how) and float(np.max(np.abs(jitter))) < 0.02
