"""Simulated RealSense cameras: "global" (L515-like, over the workspace) and "wrist"
(D405-like, on the gripper above the fingers, seeing both inner edges).

Each camera owns one worker thread for its calls. Its frames are drawn, by default
(``hal.sim.renderer: process``), by a child process holding a copy of the model: the state the
scene is drawn from is copied out of the shared MjData under ``world.lock`` at exposure and the
child renders it while the physics runs on, off this process's GIL
(:mod:`hw.sim.render_process`). With ``thread`` they are drawn on the world's one GL thread in
exposure order (GL contexts are thread-bound; :class:`hw.sim.gl.GLView`): the scene is copied
under the lock (``mjv_updateScene``) and rendered outside it. Colour and depth come from
one render pass. Depth is metric (metres along the optical axis), ``0`` where invalid
(outside ``[near, far]``, no surface, holes). Extrinsics are in the OpenCV optical convention
(x right, y down, z forward); MuJoCo cameras look down their -z with y up, hence the flip.

Timing follows the device: frames exist at ``fps`` in sim time. In real time the worker
produces them on schedule and :meth:`SimCamera.read` awaits the next one. In lockstep time
cannot pass while a task waits, so ``read`` renders a due frame at once or raises
HalTimeoutError immediately when none is due.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Self

import mujoco
import numpy as np
import numpy.typing as npt
import structlog

from hw.config import SimCameraConfig
from hw.errors import BackendUnavailableError, DeviceClosedError, HalConfigError, HalError, HalTimeoutError
from hw.interfaces import Camera
from hw.registry import BuildContext
from hw.sim.faults import DeviceWorker
from hw.sim.gl import GLView, Int32Array
from hw.types import DeviceInfo, Extrinsics, Float32Array, FloatArray, Intrinsics, RGBDFrame, UInt8Array

if TYPE_CHECKING:
    from hw.sim.world import SimWorld

log = structlog.get_logger(__name__)

ROLES = {"global": ("base", "L515 (simulated)"), "wrist": ("gripper_root", "D405 (simulated)")}
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_HOLE_BLOCK = 8  # px: depth holes are zeroed in blocks of this size
# Colour read noise of +-1 LSB (sigma ~0.8): a real sensor never delivers two bit-identical
# frames, and frozen-stream detectors rely on that. Drawn from a seeded bank at a random
# offset per frame (~0.1 ms instead of ~2 ms for fresh noise).
COLOR_READ_NOISE = True
_START_TIMEOUT_S = 20.0
_GL_TIMEOUT_S = 10.0


@dataclass(slots=True)
class _Snapshot:
    t_device: float
    t_host: float


class _FrameRenderer:
    """One camera's renderer: a :class:`hw.sim.gl.GLView` living on the world's GL thread
    (:meth:`hw.sim.world.SimWorld.gl_submit`), which draws every camera's frames one after
    another in the order they were exposed.

    ``snapshot`` (world lock held, any thread) copies the world into the scene and queues the
    frame at once; ``render`` (the camera's worker thread) waits for it. Rendering the cameras
    in exposure order on one thread, rather than on a thread each, keeps them from competing
    with each other and with the physics for the two cores, so the first frame a reader needs
    is done first."""

    def __init__(self, world: SimWorld, cam_id: int, width: int, height: int) -> None:
        self.world = world
        self.width, self.height = width, height
        self.view: GLView = world.gl_call(lambda: world.gl_adopt(GLView(world.model, cam_id, width, height)))
        self.tex_versions: dict[int, int] = {}
        self._in_flight: concurrent.futures.Future[Any] | None = None  # the frame being drawn

    def snapshot(self) -> _Snapshot:
        """Copy the world into the scene (call with world.lock held) and queue its frame."""
        self._settle()  # the queued frame reads the scene: let it finish first
        w = self.world
        self.view.update_scene(w.model, w.data)
        self._in_flight = w.gl_submit(self._draw)
        return _Snapshot(t_device=w.time, t_host=w.clock.now())

    def _draw(self) -> tuple[UInt8Array, Float32Array]:  # GL thread
        for tex, version in self.world.texture_versions.items():
            if self.tex_versions.get(tex) != version:
                self.view.upload_texture(self.world.model, tex)
                self.tex_versions[tex] = version
        return self.view.render()

    def _settle(self) -> None:
        """Wait out a frame nobody will read (errors surface on the next request)."""
        fut, self._in_flight = self._in_flight, None
        if fut is not None:
            concurrent.futures.wait([fut], timeout=_GL_TIMEOUT_S)

    def render(self) -> tuple[UInt8Array, Float32Array]:
        fut, self._in_flight = self._in_flight, None
        if fut is None:
            fut = self.world.gl_submit(self._draw)
        try:
            out: tuple[UInt8Array, Float32Array] = fut.result(_GL_TIMEOUT_S)
            return out
        except concurrent.futures.TimeoutError:
            raise HalTimeoutError(f"the GL thread did not render within {_GL_TIMEOUT_S:.0f} s") from None

    def segmentation(self) -> Int32Array:
        """Geom id per pixel (-1: no geom) of the current scene."""
        self._settle()
        return self.world.gl_call(self.view.segmentation, _GL_TIMEOUT_S)

    def close(self) -> None:
        self._settle()
        try:
            self.world.gl_call(self.view.close, _GL_TIMEOUT_S)
        except HalError:  # the world closed first and freed the view with its GL thread
            pass


def make_renderer(world: SimWorld, cam_id: int, width: int, height: int) -> _FrameRenderer:
    """The renderer ``hal.sim.renderer`` selects: ``process`` (a child process draws from a copy
    of the state, so GL work never competes with the simulation for the GIL) or ``thread``
    (on the world's GL thread in this process)."""
    if world.config.sim.renderer == "process":
        from hw.sim.render_process import ProcessRenderer

        return ProcessRenderer(world, cam_id, width, height)
    return _FrameRenderer(world, cam_id, width, height)


class SimCamera(Camera):
    """A simulated RGB-D camera (registry backend ``hw.sim.camera:SimCamera``)."""

    def __init__(self, name: str, cfg: SimCameraConfig, world: SimWorld, role: str | None = None) -> None:
        super().__init__(name)
        role = role or name
        if role not in ROLES:
            raise HalConfigError(f"sim camera role {role!r}; expected one of {sorted(ROLES)}")
        self.role = role
        self.cfg = cfg
        self.world = world
        cam_id = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_CAMERA, role))
        if cam_id < 0:
            raise HalConfigError(f"the sim scene has no {role!r} camera (is hal.cameras.{role} configured?)")
        self.cam_id = cam_id
        self._serial = cfg.serial or f"sim-{role}"
        self._period = 1.0 / cfg.fps
        self._eps = min(1e-3, 0.1 * self._period)
        fy = 0.5 * cfg.height / math.tan(math.radians(cfg.fovy_deg) / 2)
        self._intrinsics = Intrinsics(
            width=cfg.width, height=cfg.height, fx=fy, fy=fy, cx=(cfg.width - 1) / 2, cy=(cfg.height - 1) / 2
        )
        self._extrinsics = Extrinsics(parent=ROLES[role][0], matrix=self._compute_extrinsics())
        self._rng = np.random.default_rng([world.seed, 7 if role == "global" else 11])
        world.add_reset_listener(self._on_reset)
        self._renderer: _FrameRenderer | None = None
        self._rendering = False  # a lockstep frame is being rendered from the shared scene
        self._worker: DeviceWorker | None = None
        self._seq = 0
        self._dropped = 0
        self._grid_t0 = 0.0
        self._grid_k = 0
        self._last_images: tuple[UInt8Array, Float32Array] | None = None
        self._noise_bank: npt.NDArray[np.int8] | None = None
        self._latest: RGBDFrame | None = None
        self._last_read_seq = -1
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = []
        self._wlock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None

    @classmethod
    def from_config(cls, name: str, cfg: SimCameraConfig, ctx: BuildContext) -> Self:
        from hw.sim.world import world_from_context

        return cls(name, cfg, world_from_context(ctx))

    # ------------------------------------------------------------------ contract
    @property
    def serial(self) -> str:
        return self._serial

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    @property
    def extrinsics(self) -> Extrinsics:
        return self._extrinsics

    @property
    def rate_hz(self) -> float:
        return self.cfg.fps

    @property
    def dropped_frames(self) -> int:
        return self._dropped

    def info(self) -> DeviceInfo:
        return DeviceInfo(
            kind="camera",
            backend="sim",
            model=ROLES[self.role][1],
            serial=self._serial,
            extra={"role": self.role, "resolution": f"{self.cfg.width}x{self.cfg.height}", "fps": f"{self.cfg.fps:g}"},
        )

    def _compute_extrinsics(self) -> FloatArray:
        w = self.world
        with w.lock:
            mujoco.mj_forward(w.model, w.data)
            T_base_cam = np.eye(4)
            T_base_cam[:3, :3] = w.data.cam_xmat[self.cam_id].reshape(3, 3)
            T_base_cam[:3, 3] = w.data.cam_xpos[self.cam_id]
            T_base_cam = T_base_cam @ _MJ_TO_CV
            if self.role == "wrist":
                out: FloatArray = np.linalg.inv(w.T_base_groot()) @ T_base_cam
                return out
            return T_base_cam

    def _on_reset(self, seed: int | None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 7 if self.role == "global" else 11])
        # frames are due on a grid anchored at the episode's start, so that an episode's frame
        # times (and so its outcome) do not depend on where it ran in a batch
        self._grid_t0 = self.world.time
        self._grid_k = 0
        self._noise_bank = None  # drawn again from this episode's rng
        self._last_images = None

    # ------------------------------------------------------------------ lifecycle
    async def _open(self) -> None:
        self.world.acquire(self)
        self._loop = asyncio.get_running_loop()
        periodic = None if self.world.lockstep else self._pump
        self._worker = DeviceWorker(
            self.name, self.world.faults, on_start=self._start_renderer, on_stop=self._stop_renderer, periodic=periodic
        )
        await self._worker.wait_ready(_START_TIMEOUT_S)

    async def _close(self) -> None:
        worker, self._worker = self._worker, None
        if worker is not None:
            await asyncio.to_thread(worker.close)
        with self._wlock:
            waiters, self._waiters = self._waiters, []
        for loop, fut in waiters:
            loop.call_soon_threadsafe(_wake, fut)
        await asyncio.to_thread(self.world.release, self)

    def _start_renderer(self) -> None:
        try:
            self._renderer = make_renderer(self.world, self.cam_id, self.cfg.width, self.cfg.height)
            with self.world.lock:
                self._renderer.snapshot()
            self._renderer.render()  # warm-up: the first render compiles shaders (~20 ms)
            self._grid_t0 = self.world.time  # frames are due from now on, every 1/fps
            self._grid_k = 0
        except Exception as exc:
            raise BackendUnavailableError(
                f"offscreen OpenGL is unavailable ({exc}); set MUJOCO_GL=egl or MUJOCO_GL=osmesa before starting "
                f"(Debian packages: libegl1 libegl-mesa0 libgl1, or libosmesa6); now MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL', '')!r}",
                device=self.name,
            ) from exc
        log.info("sim camera renderer ready", camera=self.name, serial=self._serial)

    def _stop_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ frames (worker thread)
    def _r(self) -> _FrameRenderer:
        if self._renderer is None:
            raise DeviceClosedError("camera renderer is not running", device=self.name)
        return self._renderer

    def _capture(self, snap: _Snapshot | None = None) -> RGBDFrame:
        """Render a frame; ``snap`` is a scene snapshot already taken (lockstep), else take one."""
        r = self._r()
        frozen = self.world.faults.is_active("camera_freeze", self.role) and self._last_images is not None
        if snap is None:
            with self.world.lock:
                snap = r.snapshot()
        if frozen and self._last_images is not None:
            color, depth = self._last_images[0].copy(), self._last_images[1].copy()
        else:
            color, depth = r.render()
            color = self._read_noise(color)
            depth = self._depth_model(depth)
            self._last_images = (color, depth)
            color, depth = color.copy(), depth.copy()
        frame = RGBDFrame(
            seq=self._seq, t_host=snap.t_host, t_device=snap.t_device, color=color, depth=depth, serial=self._serial
        )
        self._seq += 1
        return frame

    def _read_noise(self, color: UInt8Array) -> UInt8Array:
        if not COLOR_READ_NOISE:
            return color
        if self._noise_bank is None:
            self._noise_bank = self._rng.integers(-1, 2, 2 * color.size, dtype=np.int8)
        off = int(self._rng.integers(0, color.size))
        noisy = color.astype(np.int16)
        noisy += self._noise_bank[off : off + color.size].reshape(color.shape)
        np.clip(noisy, 0, 255, out=noisy)
        out: UInt8Array = noisy.astype(np.uint8)
        return out

    def _depth_model(self, depth: Float32Array) -> Float32Array:
        cfg = self.cfg
        depth[(depth < cfg.near) | (depth > cfg.far)] = 0.0
        if cfg.depth_noise_std > 0:
            valid = depth > 0
            noise = self._rng.standard_normal(depth.shape).astype(np.float32)
            depth = np.where(valid, depth + noise * np.float32(cfg.depth_noise_std) * depth * depth, 0.0).astype(
                np.float32
            )
            depth[depth < 0] = 0.0
        if cfg.depth_hole_fraction > 0:
            bh = -(-cfg.height // _HOLE_BLOCK)
            bw = -(-cfg.width // _HOLE_BLOCK)
            holes = self._rng.random((bh, bw)) < cfg.depth_hole_fraction
            mask = np.repeat(np.repeat(holes, _HOLE_BLOCK, axis=0), _HOLE_BLOCK, axis=1)[: cfg.height, : cfg.width]
            depth[mask] = 0.0
        return depth

    def _due(self) -> float:
        return self._grid_t0 + self._grid_k * self._period

    def _advance_grid(self, t: float) -> int:
        """Take the frame due at ``t``; returns how many grid frames passed unread before it."""
        missed = max(0, math.floor((t + self._eps - self._due()) / self._period))
        self._grid_k += missed + 1
        return missed

    def _dropped_now(self) -> bool:
        p = self.cfg.drop_probability
        return p > 0 and float(self._rng.random()) < p

    def _pump(self) -> float:
        """Real-time frame pump (worker thread): returns the wall seconds to sleep."""
        w = self.world
        t = w.time
        if t >= self._due() - self._eps:
            self._dropped += self._advance_grid(t)
            if w.faults.is_active("camera_stop", self.role):
                pass
            elif self._dropped_now():
                self._dropped += 1
            else:
                try:
                    frame = self._capture()
                except HalError as exc:
                    if not w.closing:
                        raise
                    # the world went away before this camera was closed: nothing to draw
                    log.debug("sim camera frame skipped: the world closed", camera=self.name, error=str(exc))
                else:
                    self._publish(frame)
        wait = (self._due() - w.time) / w.config.sim.realtime_factor
        return min(max(wait, 0.0005), 0.05)

    def _publish(self, frame: RGBDFrame) -> None:
        with self._wlock:
            if self._latest is not None and self._latest.seq > self._last_read_seq:
                self._dropped += 1  # overwritten before anyone read it
            self._latest = frame
            waiters, self._waiters = self._waiters, []
        for loop, fut in waiters:
            loop.call_soon_threadsafe(_wake, fut)

    # ------------------------------------------------------------------ reads
    async def read(self, timeout: float) -> RGBDFrame:
        self._check_open()
        if self.world.lockstep:
            return await self._read_lockstep(timeout)
        return await self._read_realtime(timeout)

    async def _read_lockstep(self, timeout: float) -> RGBDFrame:
        w = self.world
        if w.faults.is_active("camera_stop", self.role):
            raise HalTimeoutError(f"no frame within {timeout:.3g} s: the stream stopped delivering", device=self.name)
        t = w.time
        due = self._due()
        if t < due - self._eps:
            raise HalTimeoutError(
                f"no new frame is due in lockstep (next at sim t={due:.4f} s, now {t:.4f} s)", device=self.name
            )
        self._dropped += self._advance_grid(t)
        if self._dropped_now():
            self._dropped += 1
            raise HalTimeoutError(f"frame at sim t={t:.4f} s was dropped", device=self.name)
        worker = self._worker
        if worker is None:
            raise DeviceClosedError("camera is not open", device=self.name)
        # The exposure happens now: the renderer's snapshot copies the state at this sim time
        # on the calling thread and queues the frame (render process or GL thread); this
        # camera's worker collects it. Virtual time may move on while the frame renders, as a
        # real camera's readout takes time.
        if self._rendering:
            # the reader of the previous frame gave up on it (an episode ended while it was
            # drawn): it finishes within the render time; virtual time holds meanwhile
            deadline = time.monotonic() + timeout
            while self._rendering:
                if time.monotonic() > deadline:
                    raise HalTimeoutError("the previous frame is still rendering", device=self.name)
                await asyncio.sleep(0.0005)
        with w.lock:
            snap = self._r().snapshot()
        self._rendering = True
        started = False

        def job() -> RGBDFrame:
            nonlocal started
            started = True
            try:
                return self._capture(snap)
            finally:
                self._rendering = False

        try:
            frame = await worker.call(job, timeout, "read")
        finally:
            if not started:  # cancelled before it ran: the shared scene is free again
                self._rendering = False
        self._last_read_seq = frame.seq
        return frame

    async def _read_realtime(self, timeout: float) -> RGBDFrame:
        if self.world.faults.is_active("camera_stop", self.role):
            await asyncio.sleep(timeout)
            raise HalTimeoutError(f"no frame within {timeout:.3g} s", device=self.name)
        loop = asyncio.get_running_loop()
        with self._wlock:
            latest = self._latest
            if latest is not None and latest.seq > self._last_read_seq:
                self._last_read_seq = latest.seq
                return latest
            fut: asyncio.Future[None] = loop.create_future()
            self._waiters.append((loop, fut))
        try:
            async with asyncio.timeout(timeout):
                await fut
        except TimeoutError:
            raise HalTimeoutError(f"no frame within {timeout:.3g} s", device=self.name) from None
        finally:
            with self._wlock:
                self._waiters = [x for x in self._waiters if x[1] is not fut]
        self._check_open()
        with self._wlock:
            latest = self._latest
            if latest is None or latest.seq <= self._last_read_seq:
                raise HalTimeoutError("woken without a new frame", device=self.name)
            self._last_read_seq = latest.seq
            return latest

    async def render_segmentation(self, timeout: float = 1.0) -> Int32Array:
        """Ground truth for tests and training data: the geom id seen at each pixel (-1 where
        no geom is), rendered now from this camera (same intrinsics as the colour stream).
        Geom ids map to names with ``mujoco.mj_id2name(world.model, mjOBJ_GEOM, id)``; the
        fingers' inner edges are ``left_edge_{k}`` / ``right_edge_{k}``."""
        self._check_open()
        worker = self._worker
        if worker is None:
            raise DeviceClosedError("camera is not open", device=self.name)

        def job() -> Int32Array:
            r = self._r()
            with self.world.lock:
                r.snapshot()
            return r.segmentation()

        return await worker.call(job, timeout, "render_segmentation")


def _wake(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)
