"""The ``vista-rt`` command line.

Commands: ``run``, ``config show``, ``config validate``, ``doctor``, ``calibrate-noise-floor``.
Global options (before or after the command): ``--config PATH``, repeatable
``--set key.path=value``, ``--log-level``, ``--log-format console|json``, ``--debug``.

Exit codes:

====  ==========================================================================
code  meaning
====  ==========================================================================
0     success (every episode succeeded; the command did what it was asked)
1     task failure: at least one episode did not succeed
2     usage or configuration error: bad option, bad config file or ``--set``,
      missing file, a command this build does not have
3     hardware/HAL error: a device failed, timed out or its SDK is missing
4     safety trip: a protective stop, or a stop latched during the run
70    internal error (a bug): rerun with ``--debug`` for the traceback
130   interrupted (Ctrl-C)
====  ==========================================================================

Every error is one line on stderr, ``vista-rt: error: ...``; ``--debug`` adds the traceback.
Heavy modules (the runtime, MuJoCo, torch) are imported inside the commands, so
``vista-rt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import os
import sys
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from vista_rt.argtypes import non_negative_int, positive_float, positive_int
from vista_rt.console import PROG, Console

if TYPE_CHECKING:
    from _typeshed import SupportsWrite

    from vista_rt.config import Config

EXIT_OK = 0
EXIT_TASK_FAILED = 1
EXIT_USAGE = 2
EXIT_HAL = 3
EXIT_SAFETY = 4
EXIT_INTERNAL = 70
EXIT_INTERRUPTED = 130

TASKS = ("grasping", "cap-unscrewing", "calligraphy")  # = vista_rt.config.TaskConfig.name (tested)
LOG_LEVELS = ("debug", "info", "warning", "error")
CALIBRATE_MISSING = (
    "calibrate-noise-floor needs the vision perception engine (vista_rt.perception.calibrate), "
    "not installed in this build"
)


class UsageError(Exception):
    """A bad command line; the message is shown after ``vista-rt: error:``."""


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, and prints help through the Console."""

    def __init__(self, *args: Any, console: Console | None = None, **kwargs: Any) -> None:
        self.console = console or Console()
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see '{self.prog} --help')")

    def _print_message(self, message: str, file: SupportsWrite[str] | None = None) -> None:
        if not message:
            return
        if file is None or file is sys.stdout:
            self.console.text(message)
        else:
            self.console.err.write(message)


# --------------------------------------------------------------------------- arguments


def _add_common(p: argparse.ArgumentParser, *, late: bool) -> None:
    """The global options. ``late`` (after the command) leaves unset options out of the namespace."""
    default: Any = argparse.SUPPRESS if late else None
    g = p.add_argument_group("global options")
    g.add_argument(
        "--config",
        type=Path,
        metavar="PATH",
        default=default,
        help="YAML config file (default: ./config.yaml if present, else the built-in defaults)",
    )
    g.add_argument(
        "--set",
        dest="set_late" if late else "set",
        action="append",
        metavar="KEY=VALUE",
        default=argparse.SUPPRESS if late else [],
        help="override a key, value parsed as YAML, e.g. --set runtime.rate_hz=30 "
        "--set safety.workspace.min=[-0.3,-0.5,0.0] --set hal.cameras.wrist=null (repeatable)",
    )
    g.add_argument("--log-level", choices=LOG_LEVELS, default=default, help="log level (default: logging.level)")
    g.add_argument(
        "--log-format", choices=("console", "json"), default=default, help="log format on stderr (default: console)"
    )
    g.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS if late else False, help="show tracebacks on errors"
    )


def _add_hal(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--hal",
        choices=("sim", "real"),
        help="sim: force the simulated backends; real: the backends configured in the config file "
        "(refused if they are all sim). Default: as configured",
    )


def build_parser(console: Console | None = None) -> _Parser:
    console = console or Console()
    parser = _Parser(
        prog=PROG,
        description="Real-time control service for VISTA-Policy (UR3 + fin-ray gripper + RealSense), "
        "with a MuJoCo simulated robot.",
        epilog="Exit codes: 0 ok, 1 task failure, 2 usage/config error, 3 hardware error, 4 safety trip, "
        "70 internal error, 130 interrupted. '%(prog)s COMMAND --help' describes each command.",
        console=console,
    )
    _add_common(parser, late=False)
    common = _Parser(add_help=False, console=console)
    _add_common(common, late=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def add(name: str, help_text: str, *, with_common: bool = True) -> _Parser:
        p: _Parser = sub.add_parser(
            name, help=help_text, description=help_text, parents=[common] if with_common else [], console=console
        )
        return p

    run = add("run", "run episodes of a task on the configured HAL and print the results and latency table")
    run.add_argument("--task", choices=TASKS, help="task to run (default: task.name)")
    _add_hal(run)
    run.add_argument("--episodes", type=positive_int, metavar="N", help="number of episodes (default: episodes)")
    mode = run.add_mutually_exclusive_group()
    mode.add_argument(
        "--realtime", dest="time_mode", action="store_const", const="realtime", help="run on the wall clock"
    )
    mode.add_argument(
        "--lockstep",
        dest="time_mode",
        action="store_const",
        const="lockstep",
        help="run the simulator on a virtual clock, faster than real time (sim only)",
    )
    run.add_argument(
        "--seed", type=non_negative_int, metavar="S", help="base seed; episode i uses S + i (default: seed)"
    )
    run.add_argument("--policy", metavar="NAME_OR_PATH", help="policy name or checkpoint path (default: policy.name)")
    run.add_argument("--no-record", action="store_true", help="do not record the episodes")
    run.add_argument("--out", type=Path, metavar="DIR", help="recordings directory (default: recorder.out_dir)")
    run.set_defaults(handler=cmd_run)

    config = add("config", "show or check the effective configuration", with_common=False)
    config_sub = config.add_subparsers(dest="config_command", metavar="ACTION", parser_class=_Parser)
    show = config_sub.add_parser(
        "show",
        help="print the effective configuration (YAML) after --config and --set",
        description="print the effective configuration (YAML) after --config and --set",
        parents=[common],
        console=console,
    )
    show.set_defaults(handler=cmd_config_show)
    validate = config_sub.add_parser(
        "validate",
        help="check a config file; one line per problem, exit 2 if any",
        description="check a config file; one line per problem, exit 2 if any",
        parents=[common],
        console=console,
    )
    validate.add_argument("path", nargs="?", type=Path, help="file to check (default: --config, else ./config.yaml)")
    validate.set_defaults(handler=cmd_config_validate)
    config.set_defaults(handler=_needs_action(config))

    doctor = add("doctor", "check each configured device (reachable, versions, serials, rates, safety state)")
    _add_hal(doctor)
    doctor.add_argument(
        "--samples",
        type=positive_int,
        default=10,
        help="frames/states read per device to measure its rate (default 10)",
    )
    doctor.add_argument(
        "--open-timeout",
        type=positive_float,
        metavar="S",
        help="seconds allowed to open each device (default: its own connect/start timeout + 5 s)",
    )
    doctor.set_defaults(handler=cmd_doctor)

    cal = add(
        "calibrate-noise-floor",
        "measure the VDF noise floor over non-contact motion and write the perception calibration file",
    )
    _add_hal(cal)
    cal.add_argument("--seconds", type=positive_float, default=10.0, help="seconds of motion to record (default 10)")
    cal.add_argument(
        "--percentile", type=positive_float, default=99.0, help="percentile of |d_i| taken as tau_noise (default 99)"
    )
    cal.add_argument("--out", type=Path, metavar="PATH", help="calibration file (default: perception.calibration_file)")
    cal.set_defaults(handler=cmd_calibrate)

    from vista_rt import evaluation, record

    evaluation.add_eval_parser(sub, parents=[common], console=console).set_defaults(handler=cmd_eval)
    record.add_record_parser(sub, parents=[common], console=console).set_defaults(handler=cmd_record)
    from vista_rt.learning import train_cli

    train_cli.add_train_parser(sub, parents=[common], console=console).set_defaults(handler=cmd_train)
    return parser


def _needs_action(p: argparse.ArgumentParser) -> Callable[[argparse.Namespace, Console], int]:
    def handler(args: argparse.Namespace, console: Console) -> int:
        raise UsageError(f"'{p.prog}' needs an action: show or validate (see '{p.prog} --help')")

    return handler


def _merged(args: argparse.Namespace) -> argparse.Namespace:
    """Global options given after the command join those given before it."""
    args.set = [*(args.set or []), *getattr(args, "set_late", [])]
    return args


# --------------------------------------------------------------------------- config helpers


def _load(args: argparse.Namespace, updates: Mapping[str, Any] | None = None) -> Config:
    from vista_rt.configio import load_config

    hal = getattr(args, "hal", None)
    cfg = load_config(args.config, args.set, updates=updates, force_sim=hal == "sim")
    if hal == "real" and cfg.hal.is_sim:
        raise UsageError(
            "--hal real: the configuration has only sim backends; set hal.arm, hal.gripper and hal.cameras "
            "to real backends in the config file (see config.yaml)"
        )
    _configure_logging(args, cfg)
    return cfg


def _configure_logging(args: argparse.Namespace, cfg: Config | None) -> None:
    from vista_rt.logs import configure_logging

    level = args.log_level or (cfg.logging.level if cfg is not None else "info")
    fmt = args.log_format or (cfg.logging.format if cfg is not None else "console")
    configure_logging(level, fmt)


def _source(args: argparse.Namespace) -> str:
    from vista_rt.configio import resolve_config_path

    path = resolve_config_path(args.config)
    base = str(path) if path is not None else "built-in defaults"
    n = len(args.set or [])
    return base + (f" + {n} override{'s' if n != 1 else ''}" if n else "")


# --------------------------------------------------------------------------- commands


def _optional_module(name: str, missing: str) -> Any:
    """Import a module another part of vista-rt provides; a UsageError saying so if this build lacks it."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and (exc.name == name or name.startswith(exc.name + ".")):
            raise UsageError(missing) from exc
        raise


def cmd_run(args: argparse.Namespace, console: Console) -> int:
    updates: dict[str, Any] = {}
    if args.task is not None:
        updates["task.name"] = args.task
    if args.episodes is not None:
        updates["episodes"] = args.episodes
    if args.time_mode is not None:
        updates["runtime.time_mode"] = args.time_mode
    if args.seed is not None:
        updates["seed"] = args.seed
    if args.policy is not None:
        updates["policy.name"] = args.policy
    if args.no_record:
        updates["recorder.enabled"] = False
    if args.out is not None:
        updates["recorder.out_dir"] = str(args.out)
    cfg = _load(args, updates)
    app = _optional_module(
        "vista_rt.app", "'run' needs the runtime service (vista_rt.app), not installed in this build"
    )
    return int(app.run(cfg, console))


def cmd_eval(args: argparse.Namespace, console: Console) -> int:
    from vista_rt import evaluation

    return evaluation.cmd_eval(args, _load(args, evaluation.eval_config_updates(args)), console)


def cmd_record(args: argparse.Namespace, console: Console) -> int:
    from vista_rt import record

    return record.cmd_record(args, _load(args, record.record_config_updates(args)), console)


def cmd_train(args: argparse.Namespace, console: Console) -> int:
    from vista_rt.learning import train_cli

    return train_cli.cmd_train(args, _load(args, train_cli.train_config_updates(args)), console)


def cmd_config_show(args: argparse.Namespace, console: Console) -> int:
    from vista_rt.configio import dump_config

    cfg = _load(args)
    console.text(f"# effective configuration ({_source(args)})\n" + dump_config(cfg))
    return EXIT_OK


def cmd_config_validate(args: argparse.Namespace, console: Console) -> int:
    if args.path is not None:
        args.config = args.path
    _load(args)
    console.line(f"config OK: {_source(args)}")
    return EXIT_OK


def cmd_doctor(args: argparse.Namespace, console: Console) -> int:
    cfg = _load(args)
    doctor = _optional_module("hw.doctor", "doctor needs the device checks (hw.doctor), not installed in this build")
    from vista_rt.runtime.clock import RealClock

    checks = asyncio.run(
        doctor.check_devices(cfg.hal, RealClock(), samples=args.samples, open_timeout=args.open_timeout)
    )
    if not checks:
        console.line("no devices configured")
        return EXIT_OK
    console.line(doctor.format_table(checks))
    failed = [c.role for c in checks if c.status.value == "fail"]
    warned = [c.role for c in checks if c.status.value == "warn"]
    if warned:
        console.note(f"warning: check {', '.join(warned)} (see the detail column)")
    if failed:
        console.error(f"{len(failed)} of {len(checks)} devices failed their check: {', '.join(failed)}")
        return EXIT_HAL
    return EXIT_OK


def cmd_calibrate(args: argparse.Namespace, console: Console) -> int:
    cfg = _load(args)
    calibrate = _optional_module("vista_rt.perception.calibrate", CALIBRATE_MISSING)
    return int(calibrate.run(cfg, console, seconds=args.seconds, percentile=args.percentile, out=args.out))


# --------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None, console: Console | None = None) -> int:
    """Entry point of the ``vista-rt`` console script; returns the exit code."""
    console = console or Console()
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(console)
        try:
            args = _merged(parser.parse_args(argv))
        except SystemExit as exc:  # --help
            return int(exc.code or 0) if isinstance(exc.code, int) else EXIT_OK
        debug = bool(getattr(args, "debug", False))
        handler = getattr(args, "handler", None)
        if handler is None:
            raise UsageError(f"a command is required: run, config, doctor, calibrate-noise-floor (see '{PROG} --help')")
        _configure_logging(args, None)
        return int(handler(args, console))
    except KeyboardInterrupt:
        console.note("interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_OK
    except BaseException as exc:
        code, message = _classify(exc)
        if debug:
            console.err.write("".join(traceback.format_exception(exc)))
        elif code == EXIT_INTERNAL:
            message += " (rerun with --debug for the traceback)"
        console.error(message)
        return code


def _classify(exc: BaseException) -> tuple[int, str]:
    """Exit code and one-line message for an exception that reached ``main``."""
    from hw.errors import HalError, ProtectiveStopError

    if isinstance(exc, SystemExit):
        return (exc.code if isinstance(exc.code, int) else EXIT_USAGE), str(exc.code or "exit")
    if isinstance(exc, UsageError):
        return EXIT_USAGE, str(exc)
    if isinstance(exc, ProtectiveStopError):
        return EXIT_SAFETY, f"safety: {exc}"
    if isinstance(exc, HalError):
        return EXIT_HAL, f"hardware: {exc}"
    from vista_rt.configio import ConfigError

    if isinstance(exc, ConfigError):
        return EXIT_USAGE, str(exc)
    from vista_rt.recording import RecorderError, RecordingError

    if isinstance(exc, RecordingError):
        return EXIT_USAGE, str(exc)
    if isinstance(exc, RecorderError):
        return EXIT_USAGE, f"recording: {exc}"
    if isinstance(exc, FileNotFoundError | PermissionError | IsADirectoryError | NotADirectoryError):
        where = f": {exc.filename}" if exc.filename else ""
        return EXIT_USAGE, f"{exc.strerror or exc}{where}"
    text = " ".join(str(exc).split()) or "(no message)"
    return EXIT_INTERNAL, f"internal error: {type(exc).__name__}: {text}"


def _silence_stdout() -> None:
    """After a closed pipe (``vista-rt config show | head``), let the interpreter exit quietly."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        return


if __name__ == "__main__":
    sys.exit(main())
