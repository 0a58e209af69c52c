"""The sim cameras' GL rendering in a child process (one per world).

Rendering on CPU (llvmpipe) costs a few milliseconds per frame, most of it in C calls that
release the GIL; but every return from such a call has to take the GIL back, and with the
physics and the event loop busy on the main thread each return waits for the interpreter's
switch interval (the same holds the other way round for every ``mj_step``). The world's
:class:`RenderServer` is a child process holding a copy of the model, in which every camera
has its view (GL context and scene); a :class:`ProcessRenderer` is one camera's handle on it:

* ``snapshot`` (world lock held) copies the state a scene is drawn from (body, geom, site,
  camera and light poses, tendon paths, and the model fields a run or a tool may change:
  colours, sizes, materials, lights, the headlight) into the view's shared memory block, takes
  the bytes of every texture whose version changed (ink on the calligraphy paper), and sends
  the request at once, so the child draws while the simulation goes on;
* ``render`` waits for the reply (the wait releases the GIL) and copies colour and metric
  depth out of the block; ``segmentation`` asks for geom ids the same way. The child copies
  the state into its MjData and MjModel, uploads the textures, builds the scene, renders and
  converts, one request after another in the order they were sent (the order of exposure).

The child is a fresh interpreter (``python -m hw.sim.render_process``, talking over a socket
pair) rather than a ``multiprocessing`` child, so it never re-imports the user's main script.
Frames are bit-identical to those of the in-process renderer (``hal.sim.renderer: thread``);
``tests/sim/test_render_process.py`` checks that on every task scene. A child that does not
answer within the timeout is killed and the call raises :class:`hw.errors.HalTimeoutError`;
a child that died raises :class:`hw.errors.HalConnectionError` (the next camera to open
starts a new one). The child exits when its socket closes, so it never outlives the process
that started it.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import mmap
import os
import pickle
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import numpy.typing as npt
import structlog

from hw.errors import BackendUnavailableError, DeviceClosedError, HalConnectionError, HalTimeoutError
from hw.sim.camera import _FrameRenderer, _Snapshot
from hw.sim.gl import GLView, Int32Array
from hw.types import Float32Array, UInt8Array

if TYPE_CHECKING:
    from hw.sim.world import SimWorld

log = structlog.get_logger(__name__)

# MjData fields mjv_updateScene reads (positions of everything it can draw)
_DATA_FIELDS = (
    "qpos",
    "mocap_pos",
    "mocap_quat",
    "act",
    "xpos",
    "xquat",
    "xmat",
    "xipos",
    "ximat",
    "subtree_com",
    "geom_xpos",
    "geom_xmat",
    "site_xpos",
    "site_xmat",
    "cam_xpos",
    "cam_xmat",
    "light_xpos",
    "light_xdir",
    "ten_length",
    "ten_wrapadr",
    "ten_wrapnum",
    "wrap_obj",
    "wrap_xpos",
    "flexvert_xpos",
)
# MjModel fields a run or a tool changes that change the picture
_MODEL_FIELDS = (
    "geom_rgba",
    "geom_size",
    "geom_matid",
    "geom_group",
    "geom_dataid",
    "geom_rbound",
    "mat_rgba",
    "mat_emission",
    "mat_specular",
    "mat_shininess",
    "mat_reflectance",
    "site_rgba",
    "site_size",
    "tendon_rgba",
    "tendon_width",
    "light_active",
    "light_castshadow",
    "light_pos",
    "light_dir",
    "light_diffuse",
    "light_ambient",
    "light_specular",
)
_HEADLIGHT_FIELDS = ("ambient", "diffuse", "specular", "active")
_START_TIMEOUT_S = 30.0
_CALL_TIMEOUT_S = 10.0


@dataclass(frozen=True, slots=True)
class _Slot:
    owner: str  # "data" | "model" | "headlight"
    name: str
    offset: int
    shape: tuple[int, ...]
    dtype: str

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


def _owner(kind: str, model: mujoco.MjModel, data: mujoco.MjData) -> Any:
    return data if kind == "data" else model if kind == "model" else model.vis.headlight


def _layout(model: mujoco.MjModel, data: mujoco.MjData, width: int, height: int) -> tuple[list[_Slot], int, int]:
    """Slots of the state block, the offset of the image block and the total size (bytes)."""
    slots: list[_Slot] = []
    off = 0
    for kind, names in (("data", _DATA_FIELDS), ("model", _MODEL_FIELDS), ("headlight", _HEADLIGHT_FIELDS)):
        obj = _owner(kind, model, data)
        for name in names:
            if not hasattr(obj, name):  # a field this MuJoCo version does not have
                continue
            arr = np.asarray(getattr(obj, name))
            slots.append(_Slot(kind, name, off, tuple(arr.shape), arr.dtype.str))
            off += -(-slots[-1].nbytes // 64) * 64
    image_off = off
    total = image_off + _image_bytes(width, height)
    return slots, image_off, total


def _image_bytes(width: int, height: int) -> int:
    n = width * height
    return -(-(n * 3) // 64) * 64 + n * 4 + n * 4  # colour, depth, geom ids


def _image_views(buf: mmap.mmap, off: int, width: int, height: int) -> tuple[UInt8Array, Float32Array, Int32Array]:
    n = width * height
    rgb = np.frombuffer(buf, dtype=np.uint8, count=n * 3, offset=off).reshape(height, width, 3)
    off += -(-(n * 3) // 64) * 64
    depth = np.frombuffer(buf, dtype=np.float32, count=n, offset=off).reshape(height, width)
    seg = np.frombuffer(buf, dtype=np.int32, count=n, offset=off + n * 4).reshape(height, width)
    return rgb, depth, seg


def _slot_views(buf: mmap.mmap, slots: list[_Slot]) -> list[tuple[_Slot, npt.NDArray[Any]]]:
    out = []
    for s in slots:
        count = int(np.prod(s.shape, dtype=np.int64))
        out.append((s, np.frombuffer(buf, dtype=np.dtype(s.dtype), count=count, offset=s.offset).reshape(s.shape)))
    return out


def _copy_in(obj: Any, name: str, src: npt.NDArray[Any]) -> None:
    dst = getattr(obj, name)
    if isinstance(dst, np.ndarray):
        np.copyto(dst, src)
    else:  # a scalar attribute (the headlight's ``active``)
        setattr(obj, name, src.item())


# --------------------------------------------------------------------------- child


@dataclass(slots=True)
class _ChildView:
    view: GLView
    buf: mmap.mmap
    state: list[tuple[_Slot, npt.NDArray[Any]]]
    rgb: UInt8Array
    depth: Float32Array
    seg: Int32Array


def _map(path: str) -> mmap.mmap:
    fd = os.open(path, os.O_RDWR)
    try:
        return mmap.mmap(fd, 0)
    finally:
        os.close(fd)


def _child_main(conn: Connection) -> None:
    """Entry point of the render process: the first message is the model, then requests
    ``(kind, request id, view id, payload)`` answered in the order they came."""
    try:
        model: mujoco.MjModel = pickle.loads(conn.recv())
        data = mujoco.MjData(model)
    except BaseException as exc:
        conn.send((-1, "error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send((-1, "ready", None))
    views: dict[int, _ChildView] = {}
    try:
        while True:
            try:
                kind, rid, vid, payload = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone
            if kind == "close":
                break
            try:
                if kind == "add":
                    cam_id, width, height, path, slots, image_off = payload
                    buf = _map(path)
                    rgb, depth, seg = _image_views(buf, image_off, width, height)
                    views[vid] = _ChildView(
                        GLView(model, cam_id, width, height), buf, _slot_views(buf, slots), rgb, depth, seg
                    )
                elif kind == "remove":
                    v = views.pop(vid, None)
                    if v is not None:
                        v.view.close()
                else:
                    v = views[vid]
                    for slot, arr in v.state:
                        _copy_in(_owner(slot.owner, model, data), slot.name, arr)
                    for tex, adr, raw in payload:
                        model.tex_data[adr : adr + len(raw)] = np.frombuffer(raw, dtype=np.uint8)
                        v.view.upload_texture(model, tex)
                    v.view.update_scene(model, data)
                    if kind == "render":
                        rgb, depth = v.view.render()
                        np.copyto(v.rgb, rgb)
                        np.copyto(v.depth, depth)
                    else:
                        np.copyto(v.seg, v.view.segmentation())
                conn.send((rid, "ok", None))
            except Exception as exc:
                conn.send((rid, "error", f"{type(exc).__name__}: {exc}"))
    finally:
        for v in views.values():
            v.view.close()  # the mappings go with the process


# --------------------------------------------------------------------------- parent


class RenderServer:
    """One world's render process: every camera's view lives in it, and requests are drawn
    in the order they were sent (the order of exposure). Replies are read by one thread that
    completes each request's future; any thread may send."""

    def __init__(self, world: SimWorld) -> None:
        self.name = "sim-render"
        with world.lock:
            model_bytes = pickle.dumps(world.model)
        parent_sock, child_sock = socket.socketpair()
        self._conn = Connection(parent_sock.detach())
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the directory holding the hw package
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "hw.sim.render_process", str(child_sock.fileno())],
                pass_fds=(child_sock.fileno(),),
                env=env,
                stdin=subprocess.DEVNULL,
            )
        except OSError as exc:
            self._conn.close()
            raise BackendUnavailableError(f"cannot start the render process: {exc}", device=self.name) from exc
        finally:
            child_sock.close()
        self._send_lock = threading.Lock()
        self._ids = itertools.count()
        self._pending: dict[int, concurrent.futures.Future[None]] = {}
        self._dead: str | None = None
        t0 = time.perf_counter()
        try:
            self._conn.send(model_bytes)
            if not self._conn.poll(_START_TIMEOUT_S):
                raise HalTimeoutError(f"render process did not start within {_START_TIMEOUT_S:.0f} s", device=self.name)
            _, status, detail = self._conn.recv()
        except (EOFError, OSError) as exc:
            self.close()
            raise BackendUnavailableError(f"render process exited during start: {exc}", device=self.name) from exc
        except BaseException:
            self.close()
            raise
        if status != "ready":
            self.close()
            raise BackendUnavailableError(f"render process failed to start: {detail}", device=self.name)
        self._reader = threading.Thread(target=self._read_replies, name="sim-render-replies", daemon=True)
        self._reader.start()
        log.debug("render process started", pid=self._proc.pid, s=round(time.perf_counter() - t0, 3))

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._dead is None and self._proc.poll() is None

    def _read_replies(self) -> None:
        reason = "render process exited"
        try:
            while True:
                rid, status, detail = self._conn.recv()
                fut = self._pending.pop(rid, None)
                if fut is None or fut.done():
                    continue
                if status == "ok":
                    fut.set_result(None)
                else:
                    fut.set_exception(HalConnectionError(f"render process failed: {detail}", device=self.name))
        except (EOFError, OSError):
            code = self._proc.poll()
            if code is not None:
                reason = f"render process exited (code {code})"
        self._fail_all(reason)

    def _fail_all(self, reason: str) -> None:
        self._dead = self._dead or reason
        with self._send_lock:
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            if not fut.done():
                fut.set_exception(HalConnectionError(self._dead, device=self.name))

    def request(self, kind: str, vid: int, payload: Any) -> concurrent.futures.Future[None]:
        """Queue a request; its future completes when the child has answered it."""
        fut: concurrent.futures.Future[None] = concurrent.futures.Future()
        with self._send_lock:
            if self._dead is not None:
                raise HalConnectionError(self._dead, device=self.name)
            rid = next(self._ids)
            self._pending[rid] = fut
            try:
                self._conn.send((kind, rid, vid, payload))
            except (BrokenPipeError, OSError) as exc:
                self._pending.pop(rid, None)
                self._dead = f"render process is gone: {exc}"
                raise HalConnectionError(self._dead, device=self.name) from exc
        return fut

    def wait(self, fut: concurrent.futures.Future[None], what: str, timeout: float = _CALL_TIMEOUT_S) -> None:
        try:
            fut.result(timeout)
        except concurrent.futures.TimeoutError:
            self.kill()
            raise HalTimeoutError(
                f"render process did not answer {what} within {timeout:.0f} s; killed", device=self.name
            ) from None

    def call(self, kind: str, vid: int, payload: Any) -> None:
        self.wait(self.request(kind, vid, payload), kind)

    def kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(2.0)
        self._fail_all("render process was killed")

    def close(self) -> None:
        """Stop the child (idempotent)."""
        if not self._conn.closed:
            try:
                with self._send_lock:
                    if self._proc.poll() is None:
                        self._conn.send(("close", -1, -1, None))
            except (BrokenPipeError, OSError):
                pass
        try:
            self._proc.wait(2.0)
        except subprocess.TimeoutExpired:
            pass
        self.kill()
        if not self._conn.closed:
            self._conn.close()


class ProcessRenderer(_FrameRenderer):
    """Same contract as the in-process renderer (``snapshot`` under the world lock, then
    ``render`` or ``segmentation`` on the camera's worker thread); the GL work runs in the
    world's render process (:meth:`hw.sim.world.SimWorld.render_server`)."""

    def __init__(self, world: SimWorld, cam_id: int, width: int, height: int) -> None:
        self.world = world
        self.width, self.height = width, height
        self.name = f"render:{mujoco.mj_id2name(world.model, mujoco.mjtObj.mjOBJ_CAMERA, cam_id)}"
        self.server = world.render_server()
        with world.lock:
            self.tex_versions = world.texture_versions
            slots, image_off, total = _layout(world.model, world.data, width, height)
        base = "/dev/shm" if Path("/dev/shm").is_dir() else None
        fd, self._path = tempfile.mkstemp(prefix="vista-rt-render-", dir=base)
        try:
            os.ftruncate(fd, total)
            self._buf = mmap.mmap(fd, total)
        finally:
            os.close(fd)
        self._state = _slot_views(self._buf, slots)
        self._rgb, self._depth, self._seg = _image_views(self._buf, image_off, width, height)
        self._textures: list[tuple[int, int, bytes]] = []
        self._in_flight = None
        self.vid = next(_VIEW_IDS)
        try:
            self.server.call("add", self.vid, (cam_id, width, height, self._path, slots, image_off))
        except BaseException:
            self._release()
            raise
        finally:
            Path(self._path).unlink(missing_ok=True)  # both sides have it mapped

    @property
    def pid(self) -> int | None:
        return self.server.pid

    def snapshot(self) -> _Snapshot:
        """Copy the state the scene is drawn from (call with world.lock held) and queue its
        frame at once: the child draws while the caller goes on, and :meth:`render` collects
        it. A failure to reach the child surfaces in :meth:`render`."""
        self._settle()  # a frame still in flight reads the block: let it finish first
        w = self.world
        m, d = w.model, w.data
        for slot, arr in self._state:
            src = getattr(_owner(slot.owner, m, d), slot.name)
            if isinstance(src, np.ndarray):
                np.copyto(arr, src)
            else:
                arr[...] = src
        for tex, version in w.texture_versions.items():
            if self.tex_versions.get(tex) != version:
                adr = int(m.tex_adr[tex])
                n = int(m.tex_width[tex]) * int(m.tex_height[tex]) * int(m.tex_nchannel[tex])
                self._textures.append((tex, adr, m.tex_data[adr : adr + n].tobytes()))
                self.tex_versions[tex] = version
        try:
            self._in_flight = self._request("render")
        except HalConnectionError:
            pass  # render() asks again and raises
        return _Snapshot(t_device=w.time, t_host=w.clock.now())

    def _request(self, kind: str) -> concurrent.futures.Future[None]:
        if self._buf.closed:
            raise DeviceClosedError("renderer is closed", device=self.name)
        textures, self._textures = self._textures, []
        try:
            return self.server.request(kind, self.vid, textures)
        except HalConnectionError:
            self._textures = textures + self._textures
            raise

    def render(self) -> tuple[UInt8Array, Float32Array]:
        fut, self._in_flight = self._in_flight, None
        if fut is None:
            fut = self._request("render")
        self.server.wait(fut, "render")
        return self._rgb.copy(), self._depth.copy()

    def segmentation(self) -> Int32Array:
        self._settle()
        self.server.wait(self._request("segment"), "segment")
        out: Int32Array = self._seg.copy()
        return out

    def _release(self) -> None:
        if not self._buf.closed:
            self._state = []
            self._rgb, self._depth, self._seg = _image_views(self._buf, 0, 0, 0)  # drop the views
            try:
                self._buf.close()
            except BufferError:  # a view is still held somewhere; the mapping goes with the object
                pass

    def close(self) -> None:
        """Remove this view from the render process (idempotent)."""
        if self._buf.closed:
            return
        self._settle()
        if self.server.alive:
            try:
                self.server.call("remove", self.vid, None)
            except (HalConnectionError, HalTimeoutError):
                pass
        self._release()


_VIEW_IDS = itertools.count()


def main(argv: list[str]) -> None:
    """``python -m hw.sim.render_process FD``: serve render requests on socket ``FD``."""
    conn = Connection(int(argv[1]))
    try:
        _child_main(conn)
    finally:
        conn.close()


if __name__ == "__main__":
    main(sys.argv)
