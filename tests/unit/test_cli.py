"""The vista-rt command line: help, config commands, exit codes and one-line errors."""

from __future__ import annotations

import importlib.util
import io
import logging
import os
import subprocess
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import structlog
import yaml

from hw.config import SimArmConfig
from hw.errors import HalTimeoutError, ProtectiveStopError
from vista_rt import cli
from vista_rt.config import Config
from vista_rt.console import Console

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Result:
    code: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        return self.err.splitlines()


def vrt(*argv: str) -> Result:
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(list(argv), Console(out, err))
    return Result(code, out.getvalue(), err.getvalue())


@pytest.fixture(autouse=True)
def _empty_cwd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """cli.main configures structlog and the root logger; leave them as other tests expect."""
    saved = structlog.get_config()
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    structlog.configure(**saved)
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture
def fake_app(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, Any]]:
    """Stands in for the runtime service (vista_rt.app) to check what the CLI hands it."""
    seen: dict[str, Any] = {"exit": 0}

    def run(cfg: Config, console: Console) -> int:
        seen["cfg"] = cfg
        console.line("fake run")
        raise_ = seen.get("raise")
        if raise_ is not None:
            raise raise_
        return int(seen["exit"])

    mod = types.ModuleType("vista_rt.app")
    mod.run = run  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "vista_rt.app", mod)
    yield seen


# ----------------------------------------------------------------------------- help


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["run", "--help"],
        ["config", "--help"],
        ["config", "show", "--help"],
        ["config", "validate", "--help"],
        ["doctor", "--help"],
        ["calibrate-noise-floor", "--help"],
    ],
)
def test_help_for_every_command(argv: list[str]) -> None:
    r = vrt(*argv)
    assert r.code == 0 and r.err == ""
    prog = " ".join(["vista-rt", *argv[:-1]])
    assert r.out.startswith(f"usage: {prog}")


def test_top_level_help_lists_commands_and_exit_codes() -> None:
    out = vrt("--help").out
    for command in ("run", "config", "doctor", "calibrate-noise-floor"):
        assert command in out
    assert "4 safety trip" in " ".join(out.split())


def test_run_help_lists_its_options() -> None:
    out = vrt("run", "--help").out
    for opt in (
        "--task",
        "--hal",
        "--episodes",
        "--realtime",
        "--lockstep",
        "--seed",
        "--policy",
        "--no-record",
        "--out",
        "--config",
        "--set",
        "--log-level",
        "--log-format",
        "--debug",
    ):
        assert opt in out


def test_console_script_help_in_a_subprocess() -> None:
    p = subprocess.run([sys.executable, "-m", "vista_rt.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("usage: vista-rt")


# ----------------------------------------------------------------------------- config show / validate


def test_config_show_prints_effective_yaml_with_overrides_before_and_after_the_command() -> None:
    r = vrt("--set", "runtime.rate_hz=15", "config", "show", "--set", "hal.cameras.wrist=null", "--set", "seed=4")
    assert r.code == 0 and r.err == ""
    data = yaml.safe_load(r.out)
    assert data["runtime"]["rate_hz"] == 15
    assert data["hal"]["cameras"]["wrist"] is None
    assert data["seed"] == 4
    assert r.out.startswith("# effective configuration (built-in defaults + 3 overrides)")


def test_config_show_output_loads_back(tmp_path: Path) -> None:
    r = vrt("config", "show", "--set", "task.name=calligraphy")
    (tmp_path / "shown.yaml").write_text(r.out)
    again = vrt("--config", str(tmp_path / "shown.yaml"), "config", "show")
    assert again.code == 0
    assert yaml.safe_load(again.out) == yaml.safe_load(r.out)


def test_config_show_reads_local_config_yaml(tmp_path: Path) -> None:
    (tmp_path / "config.yaml").write_text("seed: 42\n")
    r = vrt("config", "show")
    assert yaml.safe_load(r.out)["seed"] == 42
    assert "(config.yaml)" in r.out.splitlines()[0] or str(tmp_path / "config.yaml") in r.out.splitlines()[0]


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (
            ["--set", "runtime.rate_hz=-5", "config", "show"],
            "vista-rt: error: runtime.rate_hz: got -5 (expected a number > 0)",
        ),
        (
            ["config", "show", "--set", "runtime"],
            "vista-rt: error: --set 'runtime': expected key.path=value, e.g. runtime.rate_hz=30",
        ),
        (
            ["config", "show", "--set", "hal.arm.speed=2"],
            f"vista-rt: error: hal.arm.speed: unknown key (expected one of: {', '.join(SimArmConfig.model_fields)})",
        ),
        (["--config", "missing.yaml", "config", "show"], "vista-rt: error: config file not found: missing.yaml"),
    ],
)
def test_bad_config_is_exit_2_with_one_line(argv: list[str], line: str) -> None:
    r = vrt(*argv)
    assert (r.code, r.out, r.err_lines) == (2, "", [line])


def test_config_validate(tmp_path: Path) -> None:
    r = vrt("config", "validate", str(ROOT / "config.yaml"))
    assert (r.code, r.out.strip()) == (0, f"config OK: {ROOT / 'config.yaml'}")
    bad = tmp_path / "bad.yaml"
    bad.write_text("runtime:\n  rate_hz: -5\n  budgets: {policy: 0.5}\nseed: x\n")
    r = vrt("config", "validate", str(bad))
    assert r.code == 2
    assert r.err_lines == [
        "vista-rt: error: runtime.rate_hz: got -5 (expected a number > 0)",
        "vista-rt: error: seed: got 'x' (expected an integer)",
    ]


# ----------------------------------------------------------------------------- usage errors


@pytest.mark.parametrize(
    ("argv", "start"),
    [
        (["frobnicate"], "vista-rt: error: argument COMMAND: invalid choice: 'frobnicate'"),
        ([], "vista-rt: error: a command is required"),
        (["config"], "vista-rt: error: 'vista-rt config' needs an action"),
        (["run", "--episodes", "0"], "vista-rt: error: argument --episodes: expected an integer >= 1, got 0"),
        (["run", "--task", "juggling"], "vista-rt: error: argument --task: invalid choice: 'juggling'"),
        (["run", "--realtime", "--lockstep"], "vista-rt: error: argument --lockstep: not allowed with argument"),
        (["run", "--hal", "real"], "vista-rt: error: --hal real: the configuration has only sim backends"),
    ],
)
def test_usage_errors_are_exit_2_with_one_line(argv: list[str], start: str) -> None:
    r = vrt(*argv)
    assert r.code == 2 and r.out == ""
    assert len(r.err_lines) == 1 and r.err_lines[0].startswith(start), r.err


def test_one_line_error_and_no_traceback_from_the_real_entry_point() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(
        [sys.executable, "-m", "vista_rt.cli", "--set", "safety.workspace.min=[0,0,0.5]", "config", "show"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.splitlines() == ["vista-rt: error: safety.workspace: min.y (0) is greater than max.y (-0.1)"]
    p = subprocess.run(
        [sys.executable, "-m", "vista_rt.cli", "--debug", "--set", "seed=-1", "config", "show"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert p.returncode == 2 and "Traceback" in p.stderr
    assert p.stderr.splitlines()[-1] == "vista-rt: error: seed: got -1 (expected an integer >= 0)"


# ----------------------------------------------------------------------------- run


def test_run_flags_reach_the_runtime_config(fake_app: dict[str, Any], tmp_path: Path) -> None:
    r = vrt(
        "--set", "runtime.rate_hz=10",
        "run", "--task", "calligraphy", "--hal", "sim", "--episodes", "3", "--realtime", "--seed", "5",
        "--policy", "ckpt/vista.safetensors", "--no-record", "--out", str(tmp_path / "rec"),
    )  # fmt: skip
    assert r.code == 0, r.err
    assert r.out == "fake run\n"
    cfg: Config = fake_app["cfg"]
    assert cfg.task.name == "calligraphy" and cfg.episodes == 3 and cfg.seed == 5
    assert cfg.runtime.time_mode == "realtime" and cfg.runtime.rate_hz == 10
    assert cfg.policy.name == "ckpt/vista.safetensors"
    assert cfg.recorder.enabled is False and cfg.recorder.out_dir == tmp_path / "rec"


def test_run_flags_win_over_set(fake_app: dict[str, Any]) -> None:
    assert vrt("--set", "seed=1", "run", "--seed", "2").code == 0
    assert fake_app["cfg"].seed == 2


def test_run_defaults_come_from_the_config(fake_app: dict[str, Any]) -> None:
    assert vrt("run").code == 0
    assert fake_app["cfg"] == Config()


def test_run_hal_sim_forces_sim_backends(fake_app: dict[str, Any], tmp_path: Path) -> None:
    f = tmp_path / "real.yaml"
    f.write_text(
        "runtime: {time_mode: realtime}\nhal:\n  arm: {backend: ur3, host: 127.0.0.1}\n"
        "  gripper: {backend: robotiq, port: 'loop://'}\n"
        "  cameras: {global: {backend: realsense, serial: '1'}, wrist: null}\n"
    )
    assert vrt("--config", str(f), "run", "--hal", "sim").code == 0
    assert fake_app["cfg"].hal.is_sim
    assert vrt("--config", str(f), "run", "--hal", "real").code == 0
    assert not fake_app["cfg"].hal.is_sim


@pytest.mark.parametrize(("code"), [0, 1, 4])
def test_run_exit_code_is_the_runtime_s(fake_app: dict[str, Any], code: int) -> None:
    fake_app["exit"] = code
    assert vrt("run").code == code


@pytest.mark.parametrize(
    ("exc", "code", "line"),
    [
        (
            HalTimeoutError("no answer within 0.25 s", device="arm"),
            3,
            "vista-rt: error: hardware: arm: no answer within 0.25 s",
        ),
        (ProtectiveStopError("protective stop", device="arm"), 4, "vista-rt: error: safety: arm: protective stop"),
        (KeyboardInterrupt(), 130, "vista-rt: interrupted"),
        (
            ZeroDivisionError("division by zero"),
            70,
            "vista-rt: error: internal error: ZeroDivisionError: division by zero "
            "(rerun with --debug for the traceback)",
        ),
        (PermissionError(13, "Permission denied", "/runs"), 2, "vista-rt: error: Permission denied: /runs"),
    ],
)
def test_errors_from_the_runtime_map_to_exit_codes(
    fake_app: dict[str, Any], exc: BaseException, code: int, line: str
) -> None:
    fake_app["raise"] = exc
    r = vrt("run")
    assert (r.code, r.err_lines) == (code, [line])


def test_debug_shows_the_traceback(fake_app: dict[str, Any]) -> None:
    fake_app["raise"] = ZeroDivisionError("division by zero")
    r = vrt("--debug", "run")
    assert r.code == 70
    assert "Traceback (most recent call last)" in r.err and "ZeroDivisionError" in r.err
    assert r.err_lines[-1] == "vista-rt: error: internal error: ZeroDivisionError: division by zero"


def test_run_without_the_runtime_module(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "vista_rt.app", None)  # import fails as if the module were absent
    r = vrt("run")
    assert (r.code, r.err_lines) == (
        2,
        ["vista-rt: error: 'run' needs the runtime service (vista_rt.app), not installed in this build"],
    )


# ----------------------------------------------------------------------------- doctor and calibrate


def test_calibrate_noise_floor_without_the_vision_engine() -> None:
    if importlib.util.find_spec("vista_rt.perception.calibrate") is not None:
        pytest.skip("the vision perception engine is installed in this build")
    r = vrt("calibrate-noise-floor")
    assert (r.code, r.err_lines) == (
        2,
        [
            "vista-rt: error: calibrate-noise-floor needs the vision perception engine "
            "(vista_rt.perception.calibrate), not installed in this build"
        ],
    )


@pytest.mark.hil
def test_doctor_checks_the_simulated_devices(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("hw.doctor")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    r = vrt("doctor", "--samples", "3")
    assert r.code == 0, r.err
    lines = r.out.splitlines()
    assert lines[0].split()[:3] == ["device", "status", "backend"]
    assert [ln.split()[:3] for ln in lines[1:]] == [
        ["arm", "OK", "sim"],
        ["gripper", "OK", "sim"],
        ["cameras.global", "OK", "sim"],
        ["cameras.wrist", "OK", "sim"],
    ]


def test_doctor_exit_3_when_a_device_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    doctor = pytest.importorskip("hw.doctor")

    async def check_devices(hal: Any, clock: Any, **kw: Any) -> list[Any]:
        assert clock.now() > 0 and kw == {"samples": 10, "open_timeout": None}
        return [
            doctor.DeviceCheck("arm", "arm", "sim", doctor.CheckStatus.OK, "fine"),
            doctor.DeviceCheck("gripper", "gripper", "sim", doctor.CheckStatus.FAIL, "unreachable: no answer"),
        ]

    monkeypatch.setattr(doctor, "check_devices", check_devices)
    r = vrt("doctor")
    assert r.code == 3
    assert "unreachable: no answer" in r.out
    assert r.err_lines == ["vista-rt: error: 1 of 2 devices failed their check: gripper"]


def test_doctor_without_the_device_checks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "hw.doctor", None)  # as if this build had no hw/doctor.py
    r = vrt("doctor")
    assert (r.code, r.err_lines) == (
        2,
        ["vista-rt: error: doctor needs the device checks (hw.doctor), not installed in this build"],
    )


# ----------------------------------------------------------------------------- logging


def test_json_logs_go_to_stderr(fake_app: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    def run(cfg: Config, console: Console) -> int:
        structlog.get_logger("t").info("hello", k=1)
        return 0

    sys.modules["vista_rt.app"].run = run  # type: ignore[attr-defined]
    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["--log-format", "json", "run"], Console(out, err)) == 0
    captured = capsys.readouterr()
    assert out.getvalue() == "" and captured.out == ""
    assert '"event": "hello"' in captured.err and '"k": 1' in captured.err
