"""``python -m hw.ur3.emulator``: run a UR controller emulator on loopback.

Prints one JSON line ``{"ready": true, "control_port": N, ...}`` on stdout once every port is
bound, then serves until the side channel says ``shutdown``, SIGTERM/SIGINT arrives, or (with
``--exit-on-stdin-eof``) the parent closes stdin.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from types import FrameType

import numpy as np

from hw.types import ArmLimits
from hw.ur3 import constants as C
from hw.ur3.emulator.core import ControllerCore, ControllerModel
from hw.ur3.emulator.server import EmulatorServer, watch_stdin

CB3_VERSION = "3.15.7.106331"
E_SERIES_VERSION = "5.11.1.108318"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hw.ur3.emulator", description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1", help="loopback address to bind (default 127.0.0.1)")
    p.add_argument("--rtde-port", type=int, default=C.RTDE_PORT)
    p.add_argument("--dashboard-port", type=int, default=C.DASHBOARD_PORT)
    p.add_argument("--script-port", type=int, default=C.SCRIPT_PORT)
    p.add_argument("--control-port", type=int, default=0, help="JSON-lines side channel (0: pick a free port)")
    gen = p.add_mutually_exclusive_group()
    gen.add_argument("--cb3", action="store_true", help=f"CB3 controller, 125 Hz (PolyScope {CB3_VERSION}; default)")
    gen.add_argument("--e-series", action="store_true", help=f"e-Series controller, 500 Hz ({E_SERIES_VERSION})")
    p.add_argument("--polyscope", default="", help="explicit PolyScope version, e.g. 5.11.1.108318")
    p.add_argument("--serial", default="2018300001")
    p.add_argument("--unlock-delay", type=float, default=5.0, help="s after a protective stop before unlocking")
    p.add_argument("--home", type=float, nargs=6, default=[0.0, -0.30, 0.25, np.pi, 0.0, 0.0], metavar="X")
    p.add_argument("--max-tcp-speed", type=float, default=ArmLimits().max_tcp_speed)
    p.add_argument("--max-tcp-accel", type=float, default=ArmLimits().max_tcp_accel)
    p.add_argument("--lock-timeout", type=float, default=60.0, help="s to wait for another emulator's ports")
    p.add_argument("--exit-on-stdin-eof", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not args.host.startswith("127."):
        sys.stderr.write(f"error: --host must be a loopback address (127.x.x.x), got {args.host!r}\n")
        return 2
    version = args.polyscope or (E_SERIES_VERSION if args.e_series else CB3_VERSION)
    try:
        model = ControllerModel(polyscope=version, serial=args.serial)
        _ = model.version
    except ValueError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    limits = ArmLimits(max_tcp_speed=args.max_tcp_speed, max_tcp_accel=args.max_tcp_accel)
    core = ControllerCore(model, limits, np.asarray(args.home), unlock_delay_s=args.unlock_delay)
    server = EmulatorServer(
        core,
        args.host,
        rtde_port=args.rtde_port,
        dashboard_port=args.dashboard_port,
        script_port=args.script_port,
        control_port=args.control_port,
        lock_timeout_s=args.lock_timeout,
    )
    sys.setswitchinterval(0.0005)  # reader threads get the GIL quickly (arrival timestamps)
    try:
        control_port = server.start()
    except (OSError, TimeoutError) as exc:
        sys.stderr.write(f"error: cannot start the UR emulator on {args.host}: {exc}\n")
        return 1

    def on_signal(signum: int, frame: FrameType | None) -> None:
        server.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if args.exit_on_stdin_eof:
        watch_stdin(server)
    ready = {"ready": True, "control_port": control_port, "rate_hz": model.rate_hz, "polyscope": version}
    sys.stdout.write(json.dumps(ready) + "\n")
    sys.stdout.flush()
    while not server.wait(0.2):
        pass
    server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
