"""Socket side of the UR controller emulator: RTDE (30004), dashboard (29999), script (30003),
a JSON-lines side channel for fault injection and statistics, and the controller tick thread.

Threads: one acceptor per listener, one reader per client connection, one tick thread that
steps :class:`ControllerCore` at the controller rate with absolute deadlines and sends the
RTDE data packages. Every access to the core holds ``self.lock``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from hw.types import RobotMode, SafetyMode
from hw.ur3 import constants as C
from hw.ur3.emulator import rtde
from hw.ur3.emulator.core import ControllerCore

log = structlog.get_logger(__name__)

_SO_TIMESTAMPNS = 35  # Linux SO_TIMESTAMPNS (= SCM_TIMESTAMPNS): kernel receive time of each read
_TIMESPEC = struct.Struct("@qq")
_SEND_TIMEOUT = 0.05


def realtime_thread(priority: int) -> None:
    """SCHED_FIFO for the calling thread, as a controller's RTDE service runs; best effort.

    The RTDE reader must be blocked in recv when the next package arrives: a late reader lets
    the kernel merge queued segments, and the merged read carries one timestamp for two.
    """
    if priority <= 0:
        return
    with contextlib.suppress(PermissionError, OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def _readable(conns: list[_RtdeConn]) -> bool:
    socks = [c.sock for c in conns if c.sock.fileno() >= 0]
    if not socks:
        return False
    try:
        ready, _, _ = select.select(socks, [], [], 0)
    except (OSError, ValueError):
        return False
    return bool(ready)


class _Conn:
    """A client socket with a bounded, thread-safe send."""

    def __init__(self, server: EmulatorServer, sock: socket.socket, kind: str) -> None:
        self.server = server
        self.sock = sock
        self.kind = kind
        self.send_lock = threading.Lock()
        self.closed = False

    def send(self, data: bytes) -> bool:
        with self.send_lock:
            if self.closed:
                return False
            view = memoryview(data)
            deadline = time.monotonic() + _SEND_TIMEOUT
            try:
                while view:
                    try:
                        n = self.sock.send(view, socket.MSG_DONTWAIT)
                        view = view[n:]
                    except BlockingIOError:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            raise TimeoutError("client does not read") from None
                        select.select([], [self.sock], [], left)
            except (OSError, TimeoutError) as exc:
                log.info("emulator.client_send_failed", kind=self.kind, error=str(exc))
                self.close_locked()
                return False
            return True

    def close(self) -> None:
        with self.send_lock:
            self.close_locked()

    def close_locked(self) -> None:
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()
        self.server.forget(self)


class _RtdeConn(_Conn):
    def __init__(self, server: EmulatorServer, sock: socket.socket) -> None:
        super().__init__(server, sock, "rtde")
        self.outputs: list[tuple[rtde.Recipe, int]] = []
        self.inputs: dict[int, rtde.Recipe] = {}
        self.claimed: set[str] = set()
        self.started = False
        self._buf = bytearray()
        self._buf_t = 0.0
        self._buf_t_user = 0.0
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)

    def _fill(self, need: int) -> bool:
        # Read no more than the current message needs: each ur_rtde message is one segment, so
        # the kernel timestamp of this read is that message's arrival time.
        data, ancdata, _flags, _addr = self.sock.recvmsg(need, socket.CMSG_SPACE(_TIMESPEC.size))
        t_user = time.monotonic()
        if not data:
            return False
        t_kernel = t_user
        for level, typ, payload in ancdata:
            if level == socket.SOL_SOCKET and typ == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(payload)
                t_kernel = sec + nsec * 1e-9 - (time.time() - time.monotonic())
        self._buf += data
        self._buf_t, self._buf_t_user = t_kernel, t_user
        return True

    def _message(self) -> tuple[int, bytes, float, float] | None:
        while True:
            need = rtde.HEADER.size - len(self._buf)
            if need <= 0:
                size, cmd = rtde.HEADER.unpack_from(self._buf)
                if size < rtde.HEADER.size:
                    raise rtde.ProtocolViolation(f"RTDE header announces {size} bytes, less than the header")
                need = size - len(self._buf)
                if need <= 0:
                    body = bytes(self._buf[rtde.HEADER.size : size])
                    del self._buf[:size]
                    return cmd, body, self._buf_t, self._buf_t_user
            if not self._fill(need):
                return None

    def serve(self) -> None:
        realtime_thread(self.server.rt_priority)
        while not self.closed:
            try:
                msg = self._message()
            except (OSError, rtde.ProtocolViolation) as exc:
                log.info("emulator.rtde_read_failed", error=str(exc))
                break
            if msg is None:
                break
            cmd, body, t_kernel, t_user = msg
            if self.server.stalled:
                continue
            try:
                self._handle(cmd, body, t_kernel, t_user)
            except (rtde.ProtocolViolation, struct.error, KeyError) as exc:
                log.warning("emulator.rtde_bad_message", command=chr(cmd), error=str(exc))
                self.send(rtde.text_message(f"bad message {chr(cmd)!r}: {exc}", level=2))
        self.close()

    def _handle(self, cmd: int, body: bytes, t_kernel: float, t_user: float) -> None:
        srv = self.server
        if cmd == rtde.CMD_DATA_PACKAGE:
            recipe = self.inputs.get(body[0]) if body else None
            if recipe is None:
                raise rtde.ProtocolViolation(f"data package for unknown input recipe {body[:1]!r}")
            values = recipe.unpack(body[1:])
            with srv.lock:
                srv.core.write_inputs(values, time.monotonic(), t_kernel, t_user)
        elif cmd == rtde.CMD_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", body[:2])
            self.send(rtde.frame(cmd, bytes([1 if version <= rtde.PROTOCOL_VERSION else 0])))
        elif cmd == rtde.CMD_GET_URCONTROL_VERSION:
            self.send(rtde.frame(cmd, struct.pack(">IIII", *srv.core.model.version)))
        elif cmd == rtde.CMD_SETUP_OUTPUTS:
            (freq,) = struct.unpack(">d", body[:8])
            names = rtde.split_names(body[8:])
            types = rtde.lookup_types(names, rtde.OUTPUT_TYPES)
            rid = len(self.outputs) + 1
            if "NOT_FOUND" not in types and names:
                decim = max(1, round(srv.core.rate_hz / freq)) if freq > 0 else 1
                self.outputs.append((rtde.Recipe.build(rid, names, types), decim))
            else:
                rid = 0
            self.send(rtde.frame(cmd, bytes([rid]) + ",".join(types).encode()))
        elif cmd == rtde.CMD_SETUP_INPUTS:
            names = rtde.split_names(body)
            types = rtde.lookup_types(names, rtde.INPUT_TYPES)
            with srv.lock:
                taken = srv.claimed_inputs(exclude=self)
            types = ["IN_USE" if n in taken and t != "NOT_FOUND" else t for n, t in zip(names, types, strict=True)]
            rid = 0
            if names and all(t not in ("NOT_FOUND", "IN_USE") for t in types):
                rid = len(self.inputs) + 1
                self.inputs[rid] = rtde.Recipe.build(rid, names, types)
                self.claimed.update(names)
            self.send(rtde.frame(cmd, bytes([rid]) + ",".join(types).encode()))
        elif cmd == rtde.CMD_START:
            self.started = bool(self.outputs) or bool(self.inputs)
            self.send(rtde.frame(cmd, bytes([1 if self.started else 0])))
        elif cmd == rtde.CMD_PAUSE:
            self.started = False
            with srv.lock:
                srv.core.stats.pauses += 1
            self.send(rtde.frame(cmd, bytes([1])))
        elif cmd == rtde.CMD_TEXT_MESSAGE:
            with srv.lock:
                srv.core.stats.text_messages.append(body[1:].decode(errors="replace"))
        else:
            self.send(rtde.text_message(f"unknown RTDE command {cmd}", level=2))


class EmulatorServer:
    def __init__(
        self,
        core: ControllerCore,
        host: str = "127.0.0.1",
        *,
        rtde_port: int = C.RTDE_PORT,
        dashboard_port: int = C.DASHBOARD_PORT,
        script_port: int = C.SCRIPT_PORT,
        control_port: int = 0,
        lock_timeout_s: float = 60.0,
        rt_priority: int = 30,
    ) -> None:
        self.core = core
        self.rt_priority = rt_priority
        self.host = host
        self.ports = {"rtde": rtde_port, "dashboard": dashboard_port, "script": script_port}
        self.control_port = control_port
        self.lock_timeout_s = lock_timeout_s
        self.lock = threading.RLock()
        self.stalled = False
        self.refusing = False
        self._conns: set[_Conn] = set()
        self._listeners: dict[str, socket.socket] = {}
        self._control: socket.socket | None = None
        self._stop = threading.Event()
        self._lockfile: int | None = None
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> int:
        """Bind every port (waiting for a concurrent emulator to finish) and start the threads.

        Returns the side channel's port.
        """
        self._take_host_lock()
        for kind in self.ports:
            self._listen(kind)
        ctl = socket.create_server((self.host, self.control_port), reuse_port=False)
        self._control = ctl
        self.control_port = ctl.getsockname()[1]
        self._spawn(self._accept_control, "control-accept")
        self._spawn(self._tick_loop, "tick")
        return self.control_port

    def _take_host_lock(self) -> None:
        """ur_rtde's ports are fixed, so emulators on one host take turns (flock, freed on exit)."""
        path = Path("/tmp") / f"vista-rt-ur-emulator-{self.host}-{self.ports['rtde']}.lock"
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        deadline = time.monotonic() + self.lock_timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    os.close(fd)
                    raise TimeoutError(
                        f"another UR emulator holds {self.host} ports for more than {self.lock_timeout_s:.0f} s"
                    ) from None
                time.sleep(0.1)
        self._lockfile = fd

    def _listen(self, kind: str) -> None:
        port = self.ports[kind]
        deadline = time.monotonic() + 15.0
        while True:
            try:
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind((self.host, port))
                sock.listen(8)
                break
            except OSError as exc:
                sock.close()
                if exc.errno != errno.EADDRINUSE or time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self._listeners[kind] = sock
        self._spawn(lambda: self._accept(kind, sock), f"{kind}-accept")

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=f"ur-emulator-{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for sock in list(self._listeners.values()):
            with contextlib.suppress(OSError):
                sock.close()
        self._listeners.clear()
        if self._control is not None:
            with contextlib.suppress(OSError):
                self._control.close()
        for c in list(self._conns):
            c.close()
        fd, self._lockfile = self._lockfile, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`stop` (True) or ``timeout`` (False)."""
        return self._stop.wait(timeout)

    def forget(self, conn: _Conn) -> None:
        with self.lock:
            self._conns.discard(conn)

    def claimed_inputs(self, exclude: _Conn) -> set[str]:
        out: set[str] = set()
        for c in self._conns:
            if isinstance(c, _RtdeConn) and c is not exclude and not c.closed:
                out |= c.claimed
        return out

    # ------------------------------------------------------------------ accept
    def _accept(self, kind: str, sock: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                client, _addr = sock.accept()
            except OSError:
                return
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn: _Conn
            if kind == "rtde":
                rconn = _RtdeConn(self, client)
                conn, serve = rconn, rconn.serve
            elif kind == "dashboard":
                conn = _Conn(self, client, kind)
                serve = self._dashboard_serve(conn)
            else:
                conn = _Conn(self, client, kind)
                serve = self._script_serve(conn)
            with self.lock:
                self._conns.add(conn)
            self._spawn(serve, f"{kind}-client")

    # ------------------------------------------------------------------ tick
    def _tick_loop(self) -> None:
        # below the readers (which only timestamp and store) and below a local driver's cycle:
        # on one small machine the emulator must not preempt the client it measures
        realtime_thread(max(1, self.rt_priority // 3))
        period = self.core.dt
        next_t = time.monotonic() + period
        tick = 0
        while not self._stop.is_set():
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            if self.stalled:
                next_t += period
                continue
            with self.lock:
                skipped = int((now - next_t) // period)
                if skipped > 0:  # late by whole cycles: the controller clock still follows wall time
                    self.core.stats.overruns += skipped
                    self.core.t_controller += skipped * period
                    next_t += skipped * period
                rtde_conns = [c for c in self._conns if isinstance(c, _RtdeConn) and not c.closed]
                self.core.tick(now, input_pending=_readable(rtde_conns))
                values = self.core.outputs()
                conns = [c for c in rtde_conns if c.started]
                change = self.core.stats.safety_change
            sent = False
            for c in conns:
                for recipe, decim in c.outputs:
                    if tick % decim == 0:
                        sent = c.send(recipe.pack(values)) or sent
            if sent and change and "t_first_sent" not in change:
                change["t_first_sent"] = time.monotonic()
            tick += 1
            next_t += period

    # ------------------------------------------------------------------ dashboard
    def _dashboard_serve(self, conn: _Conn) -> Callable[[], None]:
        def serve() -> None:
            while self.stalled and not conn.closed:
                time.sleep(0.01)
            if not conn.send(b"Connected: Universal Robots Dashboard Server\n"):
                return
            buf = b""
            while not conn.closed:
                try:
                    data = conn.sock.recv(4096)
                except OSError:
                    break
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if self.stalled:
                        continue
                    reply = self._dashboard(line.decode(errors="replace").strip())
                    conn.send(reply.encode() + b"\n")
                    if reply == "Disconnected":
                        conn.close()
            conn.close()

        return serve

    def _dashboard(self, line: str) -> str:
        now = time.monotonic()
        cmd = line.lower()
        core = self.core
        with self.lock:
            if cmd == "polyscopeversion":
                return f"URSoftware {core.model.polyscope} (Sep 07 2021)"
            if cmd == "get serial number":
                return core.model.serial
            if cmd == "get robot model":
                return core.model.model
            if cmd == "robotmode":
                return f"Robotmode: {core.robot_mode.name}"
            if cmd == "safetymode":
                return f"Safetymode: {core.safety_mode.name}"
            if cmd == "safetystatus":
                return f"Safetystatus: {core.safety_mode.name}"
            if cmd == "unlock protective stop":
                return core.unlock_protective_stop(now)
            if cmd == "close safety popup":
                return "closing safety popup"
            if cmd == "close popup":
                return "closing popup"
            if cmd.startswith("popup "):
                return "showing popup"
            if cmd == "power on":
                if core.robot_mode < RobotMode.POWER_ON:
                    core.set_robot_mode(RobotMode.IDLE, now)
                return "Powering on"
            if cmd == "power off":
                core.set_robot_mode(RobotMode.POWER_OFF, now)
                return "Powering off"
            if cmd == "brake release":
                if core.robot_mode >= RobotMode.POWER_ON:
                    core.set_robot_mode(RobotMode.RUNNING, now)
                return "Brake releasing"
            if cmd == "restart safety":
                core.set_safety_mode(SafetyMode.NORMAL, now)
                core.set_robot_mode(RobotMode.POWER_OFF, now)
                return "Restarting safety"
            if cmd == "stop":
                core.stop_program("dashboard stop", now)
                return "Stopped"
            if cmd == "play":
                return "Failed to execute: play"
            if cmd == "pause":
                return "Failed to execute: pause"
            if cmd == "programstate":
                state = "PLAYING" if core.program_running else "STOPPED"
                return f"{state} rtde_control"
            if cmd == "running":
                return f"Program running: {'true' if core.program_running else 'false'}"
            if cmd == "is in remote control":
                return "true"
            if cmd == "get loaded program":
                return "No program loaded"
            if cmd == "isprogramsaved":
                return "true <unnamed>"
            if cmd.startswith("addtolog "):
                return "Added log message"
            if cmd.startswith("setuserrole "):
                return "Setting user role: " + line.split(" ", 1)[1]
            if cmd == "quit":
                return "Disconnected"
            if cmd == "shutdown":
                return "Shutting down"
        return f"could not understand: '{line}'"

    # ------------------------------------------------------------------ script port
    def _script_serve(self, conn: _Conn) -> Callable[[], None]:
        def serve() -> None:
            text = ""
            while not conn.closed:
                try:
                    data = conn.sock.recv(65536)
                except OSError:
                    break
                if not data:
                    break
                text += data.decode(errors="replace")
                text = self._programs(text)
            conn.close()

        return serve

    def _programs(self, text: str) -> str:
        """Run every complete ``def name(): ... end`` program in ``text``; return the rest."""
        while True:
            lines = text.split("\n")
            start = next((i for i, ln in enumerate(lines) if ln.startswith(("def ", "sec "))), None)
            if start is None:
                return "" if len(lines) == 1 and not lines[0].strip() else text
            end = next((i for i in range(start + 1, len(lines) - 1) if lines[i].rstrip() == "end"), None)
            if end is None:
                return "\n".join(lines[start:])
            program = "\n".join(lines[start : end + 1])
            if not self.stalled:
                with self.lock:
                    self.core.start_program(program, time.monotonic())
            text = "\n".join(lines[end + 1 :])

    # ------------------------------------------------------------------ side channel
    def _accept_control(self) -> None:
        ctl = self._control
        while ctl is not None and not self._stop.is_set():
            try:
                client, _addr = ctl.accept()
            except OSError:
                return
            self._spawn(lambda c=client: self._control_serve(c), "control-client")  # type: ignore[misc]

    def _control_serve(self, client: socket.socket) -> None:
        with client, client.makefile("rwb") as f:
            for raw in f:
                try:
                    req = json.loads(raw)
                    reply = self.handle_control(req)
                except Exception as exc:  # a bad request must not end the emulator
                    reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                f.write(json.dumps(reply).encode() + b"\n")
                f.flush()
                if reply.get("shutdown"):
                    self.stop()
                    return

    def handle_control(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req.get("cmd")
        now = time.monotonic()
        core = self.core
        out: dict[str, Any] = {"ok": True, "t": now}
        if cmd == "ping":
            pass
        elif cmd == "stats":
            with self.lock:
                out.update(core.snapshot())
                if req.get("arrivals", False):
                    out["servo_arrivals"] = list(core.stats.servo_arrivals)
                    out["servo_arrivals_user"] = list(core.stats.servo_arrivals_user)
                if req.get("clear", False):
                    core.stats.servo_arrivals.clear()
                    core.stats.servo_arrivals_user.clear()
                    core.stats.commands.clear()
                    core.stats.command_log.clear()
                    core.stats.max_speed = core.stats.max_accel = 0.0
                out["stalled"] = self.stalled
                out["refusing"] = self.refusing
                out["connections"] = sorted(c.kind for c in self._conns)
        elif cmd == "protective_stop":
            with self.lock:
                core.set_safety_mode(SafetyMode.PROTECTIVE_STOP, now)
        elif cmd == "safety_mode":
            with self.lock:
                core.set_safety_mode(SafetyMode(int(req["mode"])), now)
        elif cmd == "robot_mode":
            with self.lock:
                core.set_robot_mode(RobotMode(int(req["mode"])), now)
        elif cmd == "script_stop":
            with self.lock:
                core.stop_program("stopped from the side channel", now)
        elif cmd == "stall":
            self.stalled = bool(req.get("on", True))
        elif cmd == "disconnect":
            if req.get("refuse", True):
                self.refusing = True
                for sock in list(self._listeners.values()):
                    with contextlib.suppress(OSError):
                        sock.close()
                self._listeners.clear()
            with self.lock:
                conns = list(self._conns)
            for c in conns:
                c.close()
        elif cmd == "resume":
            self.stalled = False
            if self.refusing:
                self.refusing = False
                for kind in self.ports:
                    self._listen(kind)
        elif cmd == "set_tcp_force":
            with self.lock:
                core.tcp_force[:] = np.asarray(req["force"], dtype=np.float64)
        elif cmd == "set_pose":
            with self.lock:
                core.home_pose = np.asarray(req["pose"], dtype=np.float64)
                core.pose = core.home_pose.copy()
                core.halt()
        elif cmd == "reset":
            self.handle_control({"cmd": "resume"})
            with self.lock:
                conns = list(self._conns)
            for c in conns:
                c.close()
            with self.lock:
                core.reset()
        elif cmd == "shutdown":
            out["shutdown"] = True
        else:
            return {"ok": False, "error": f"unknown side-channel command {cmd!r}"}
        return out


def watch_stdin(server: EmulatorServer) -> None:
    """End the emulator when its parent closes our stdin (the parent died or is done)."""

    def run() -> None:
        with contextlib.suppress(OSError):
            while os.read(0, 64):
                pass
        server.stop()

    threading.Thread(target=run, name="ur-emulator-stdin", daemon=True).start()
